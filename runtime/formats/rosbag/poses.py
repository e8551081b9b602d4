"""Poses from a bag: the tf tree (static and dynamic transforms, chains, lookups at a stamp), pose
topics, ``--poses`` and ``--extrinsics`` parsing, and :class:`PoseSource` (``world_from_camera``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...log import get_logger
from ..bagscan import BagError
from ..posetrack import DEFAULT_MAX_POSE_GAP_S, MAX_POSE_GAP_S, PoseTrack, _matrix
from .bag import POSE_TYPES, Bag, frame_name, stamp_ns

log = get_logger("rosbag")


def _transform_matrix(transform) -> np.ndarray:
    t, q = transform.translation, transform.rotation
    return _matrix(np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w], dtype=np.float64))


class TfTree:
    """``/tf`` and ``/tf_static``: per child frame its parent and its transform (a fixed matrix or a
    :class:`PoseTrack`); ``lookup(parent, child, stamp)`` chains them through the common ancestor."""

    def __init__(self):
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        self.dynamic: dict[str, PoseTrack] = {}

    def add(self, message, static: bool, where: str = "") -> None:
        for transform in message.transforms:
            parent, child = frame_name(transform.header.frame_id), frame_name(transform.child_frame_id)
            if not parent or not child or parent == child:
                continue
            if static:  # a fixed edge: a non-finite one would make every pose through it NaN
                t, q = transform.transform.translation, transform.transform.rotation
                values = np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w], dtype=np.float64)
                if not np.isfinite(values).all() or np.linalg.norm(values[3:]) < 1e-9:
                    raise BagError(
                        f"{where}/tf_static {parent} -> {child}: the transform is not finite (translation {values[:3].tolist()}, "
                        f"rotation xyzw {values[3:].tolist()}); refused: every pose through it would be wrong"
                    )
            self.parent.setdefault(child, parent)
            if self.parent[child] != parent:
                continue  # tf allows one parent per frame; a second is a publisher's mistake: the first stands
            if static:
                self.static[child] = _transform_matrix(transform.transform)
            else:
                t, q = transform.transform.translation, transform.transform.rotation
                self.dynamic.setdefault(child, PoseTrack()).add(stamp_ns(transform.header), (t.x, t.y, t.z), (q.x, q.y, q.z, q.w))

    def frames(self) -> list[str]:
        return sorted(set(self.parent) | set(self.parent.values()))

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.parent and len(chain) <= len(self.parent):
            chain.append(self.parent[chain[-1]])
        return chain

    def check(self, parent: str, child: str, where: str) -> None:
        """An error naming the frames seen when ``parent`` and ``child`` never connect."""
        frames = self.frames()
        missing = [f for f in (parent, child) if f not in frames]
        up, down = self._chain(child), self._chain(parent)
        if missing or not set(up) & set(down):
            trees = {}
            for frame in frames:
                trees.setdefault(self._chain(frame)[-1], []).append(frame)
            listing = "; ".join(f"tree {root}: {', '.join(sorted(members))}" for root, members in sorted(trees.items())) or "none"
            what = f"frame(s) {', '.join(repr(m) for m in missing)} never appear" if missing else "they never connect"
            raise BagError(f"{where}: no tf chain from {parent!r} to {child!r} ({what}); frames seen: {listing}")

    def _to_root(self, frame: str, stop: str, stamp: int, max_gap_s: float) -> tuple[np.ndarray | None, str]:
        """stop_from_frame, walking up the tree."""
        T = np.eye(4)
        while frame != stop:
            if frame in self.static:
                edge = self.static[frame]
            else:
                edge, why = self.dynamic[frame].at(stamp, max_gap_s)
                if edge is None:
                    return None, f"tf {self.parent[frame]} -> {frame}: {why}"
            T = edge @ T
            frame = self.parent[frame]
        return T, ""

    def lookup(self, parent: str, child: str, stamp: int, max_gap_s: float) -> tuple[np.ndarray | None, str]:
        """(parent_from_child at ``stamp``, "") or (None, why not)."""
        up = self._chain(child)
        common = next(f for f in self._chain(parent) if f in up)
        root_from_child, why = self._to_root(child, common, stamp, max_gap_s)
        if root_from_child is None:
            return None, why
        root_from_parent, why = self._to_root(parent, common, stamp, max_gap_s)
        if root_from_parent is None:
            return None, why
        return np.linalg.solve(root_from_parent, root_from_child), ""


@dataclass
class PoseSpec:
    """``tf:PARENT:CHILD`` or ``topic:/odom``."""

    kind: str  # "tf" or "topic"
    parent: str = ""
    child: str = ""
    topic: str = ""

    @classmethod
    def parse(cls, text: str, option: str = "--poses") -> "PoseSpec":
        if text.startswith("tf:"):
            parts = text.split(":")
            if len(parts) != 3 or not parts[1] or not parts[2]:
                raise BagError(f"{option} {text!r}: expected tf:PARENT:CHILD (e.g. tf:map:camera_optical)")
            return cls("tf", parent=frame_name(parts[1]), child=frame_name(parts[2]))
        if text.startswith("topic:") and len(text) > len("topic:"):
            return cls("topic", topic=text[len("topic:") :])
        raise BagError(
            f"{option} {text!r}: expected tf:PARENT:CHILD or topic:/TOPIC (nav_msgs/Odometry, PoseStamped, PoseWithCovarianceStamped)"
        )

    def topics(self) -> list[str]:
        return ["/tf", "/tf_static"] if self.kind == "tf" else [self.topic]

    def __str__(self) -> str:
        return f"tf:{self.parent}:{self.child}" if self.kind == "tf" else f"topic:{self.topic}"


def parse_extrinsics(text: str | None) -> np.ndarray | None:
    """``body_from_camera`` from ``"x y z qx qy qz qw"`` (ROS order) or a YAML file with
    ``translation: [x, y, z]`` and ``rotation: [qx, qy, qz, qw]``."""
    if text is None:
        return None
    import yaml

    values = None
    path = Path(text)
    if len(text.split()) == 7:
        try:
            values = [float(v) for v in text.split()]
        except ValueError:
            raise BagError(f"--extrinsics {text!r}: expected 'x y z qx qy qz qw' (numbers) or a YAML file") from None
    elif path.is_file():
        try:
            data = yaml.safe_load(path.read_text())
            values = [float(v) for v in data["translation"]] + [float(v) for v in data["rotation"]]
        except (yaml.YAMLError, KeyError, TypeError, ValueError) as error:
            raise BagError(f"{path}: extrinsics YAML needs translation: [x, y, z] and rotation: [qx, qy, qz, qw] ({error})") from None
    else:
        raise BagError(f"--extrinsics {text!r}: expected 'x y z qx qy qz qw' or an existing YAML file")
    if len(values) != 7 or not np.all(np.isfinite(values)) or np.linalg.norm(values[3:]) < 1e-9:
        raise BagError(f"--extrinsics {text!r}: need 3 finite translations and a non-zero quaternion qx qy qz qw")
    q = np.asarray(values[3:]) / np.linalg.norm(values[3:])
    return _matrix(np.concatenate([values[:3], q]))


class PoseSource:
    """The poses of a bag per :class:`PoseSpec`, read in one pass over the pose topics only:
    ``world_from_camera(stamp_ns)`` -> (4x4 or None, why not)."""

    def __init__(self, bag: Bag, spec: PoseSpec, max_gap_s: float = DEFAULT_MAX_POSE_GAP_S, extrinsics: np.ndarray | None = None):
        if not (0 < max_gap_s <= MAX_POSE_GAP_S):
            raise BagError(f"--max-pose-gap must be > 0 and <= {MAX_POSE_GAP_S:g} seconds, got {max_gap_s}")
        self.spec, self.max_gap_s = spec, float(max_gap_s)
        self.body_from_camera = extrinsics
        self.tree = TfTree() if spec.kind == "tf" else None
        self.track = PoseTrack() if spec.kind == "topic" else None
        self.world_frame = spec.parent
        where = str(bag.path)
        if spec.kind == "tf":
            present = [t for t in spec.topics() if t in bag.topics]
            if not present:
                raise BagError(f"{where}: --poses {spec}: the bag has no /tf or /tf_static topic (topics: {', '.join(sorted(bag.topics))})")
            for message in bag.messages(present):
                self.tree.add(message.data, static=message.topic == "/tf_static", where=f"{where}: ")
            self.tree.check(spec.parent, spec.child, f"{where}: --poses {spec}")
            if "optical" not in spec.child:
                log.warning(
                    f"--poses {spec}: hierloc's camera frame is the optical frame (x right, y down, z forward); "
                    f"{spec.child!r} does not say it is one (ROS' camera_link is x forward)"
                )
        else:
            bag.require_topic(spec.topic, POSE_TYPES, "pose")
            for message in bag.messages([spec.topic]):
                msg = message.data
                pose = msg.pose.pose if message.msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
                self.world_frame = frame_name(msg.header.frame_id)
                p, q = pose.position, pose.orientation
                self.track.add(stamp_ns(msg.header), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
            if not len(self.track):
                raise BagError(f"{where}: --poses {spec}: the topic has no valid pose")

    def world_from_camera(self, stamp: int) -> tuple[np.ndarray | None, str]:
        if self.tree is not None:
            T, why = self.tree.lookup(self.spec.parent, self.spec.child, stamp, self.max_gap_s)
        else:
            T, why = self.track.at(stamp, self.max_gap_s)
        if T is not None and self.body_from_camera is not None:
            T = T @ self.body_from_camera
        return T, why
