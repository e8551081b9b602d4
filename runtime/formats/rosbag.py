"""ROS bags without ROS (issue 20): images, intrinsics and poses from a ROS 1 ``.bag`` or a ROS 2 bag
(SQLite ``.db3`` or ``.mcap``), read with ``rosbags`` (the ``[ros]`` extra), streamed: a bag is never
loaded whole, and memory does not grow with its length (only the poses, a few numbers each, are kept).

* **images**: ``sensor_msgs/Image`` (``mono8``, ``bgr8``, ``rgb8``, ``bgra8``, ``rgba8``; ``mono16`` only
  when it converts to 8 bits exactly) and ``sensor_msgs/CompressedImage`` (JPEG, PNG). A ``mono8``
  image is a view of the message's buffer (no copy). Its time is the header stamp.
* **intrinsics**: ``sensor_msgs/CameraInfo`` (``--camera-info-topic``; by default the ``camera_info``
  beside the image topic: ``/cam/image_raw`` and ``/cam/image_raw/compressed`` -> ``/cam/camera_info``).
  Distortion ``plumb_bob``, ``rational_polynomial`` and ``equidistant`` is removed from each image
  with OpenCV maps computed once per camera (:class:`Undistorter`); the undistorted image's camera is
  ``P``'s left 3x3 (what ROS' ``image_proc`` publishes as ``image_rect``) when ``R`` is the identity,
  else ``K``. ROS puts the centre of the top-left pixel at 0 (OpenCV), hierloc at 0.5 (COLMAP): the
  principal point gains 0.5 here, once.
* **poses**: ``tf:PARENT:CHILD`` looks PARENT <- CHILD up through ``/tf`` and ``/tf_static`` (chains of
  static and dynamic transforms; ``PARENT_from_CHILD`` is the camera's ``world_from_camera`` when CHILD
  is the camera's optical frame, x right, y down, z forward); ``topic:/odom`` reads
  ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or ``PoseWithCovarianceStamped`` (the body's
  pose; ``extrinsics`` is ``body_from_camera``). Each dynamic transform is interpolated at the image
  stamp (linear in translation, slerp in rotation) between two samples no more than ``max_pose_gap``
  seconds apart; an image outside is skipped and counted (``BagFrames.stats``).

Errors are :class:`BagError` (a ``ValueError``: the command line prints one line, no traceback): a topic
that is not there (the image topics that are are listed), a bag that was cut short or is still being
written (what is complete is read, and the message says where it stopped; :mod:`hierloc.formats.bagscan`),
no camera_info and no ``--camera``, tf frames that never connect (the frames seen are named), image
stamps going backwards, an image whose size disagrees with its camera_info.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..geometry import Camera, pose_matrix, qvec_to_rotmat
from ..images import DEFAULT_MAX_IMAGE_PIXELS, image_size_from_header
from ..log import get_logger
from .bagscan import BagError

log = get_logger("rosbag")

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
DEFAULT_MAX_POSE_GAP_S = 0.2


def require_rosbags():
    """The ``rosbags`` package, or an error naming the extra that installs it."""
    try:
        import rosbags  # noqa: F401
        from rosbags.highlevel import AnyReader  # noqa: F401
    except ImportError:
        raise BagError("reading ROS bags needs the 'ros' extra: pip install 'hierloc[ros]' (rosbags)") from None
    import rosbags

    return rosbags


def typestore():
    require_rosbags()
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def ros1_typestore():
    """ROS 1 Noetic's message types, with ``tf2_msgs/TFMessage`` (which rosbags' Noetic store lacks)."""
    require_rosbags()
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    if TF_TYPE not in store.types:
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", TF_TYPE))
    return store


# --- opening a bag -------------------------------------------------------------------------------
def bag_kind(path: Path) -> str:
    """``ros1``, ``ros2`` (a folder with metadata.yaml, or a .db3 / .mcap file) or an error."""
    if path.is_file() and (path.suffix == ".bag" or path.name.endswith(".bag.active")):
        return "ros1"
    if path.is_dir() or path.suffix in (".db3", ".mcap"):
        return "ros2"
    raise BagError(f"{path}: not a ROS bag (a ROS 1 .bag file, or a ROS 2 bag folder with metadata.yaml, .db3 or .mcap)")


@dataclass
class Message:
    topic: str
    msgtype: str
    log_time_ns: int  # when the recorder received it
    data: object  # the deserialized message


class Bag:
    """One bag, read message by message. ``messages(topics)`` streams the named topics in log-time
    order; a bag that cannot be opened whole (cut short, still being written: no index, no
    metadata.yaml) is scanned record by record up to where it stops (``truncated`` then says where)."""

    def __init__(self, path: str | os.PathLike):
        require_rosbags()
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{self.path}: bag not found")
        self.kind = bag_kind(self.path)
        self.store = typestore()
        self.truncated = ""  # where a damaged bag stopped ("" when the bag is whole)
        self._scan = None
        self._topics = self._read_topics()

    def _reader(self):
        from rosbags.highlevel import AnyReader

        path = self.path
        if self.kind == "ros2" and path.is_file():
            path = path.parent
        return AnyReader([path], default_typestore=self.store)

    def _read_topics(self) -> dict[str, str]:
        from .bagscan import BagScan

        try:
            with self._reader() as reader:
                return {name: info.msgtype for name, info in reader.topics.items()}
        except Exception as error:  # rosbags raises its own errors, FileNotFoundError for a missing metadata.yaml, ...
            self._scan = BagScan(self.path, self.kind, self.store)
            try:
                topics = self._scan.topics()
            except Exception as scan_error:  # BagError, or a damaged record's bytes (UnicodeDecodeError, struct.error)
                raise BagError(f"{self.path}: cannot read the bag ({error}; scanning it: {scan_error})") from None
            log.warning(f"{self.path}: the bag is not complete ({error}); reading what was written")
            return topics

    @property
    def topics(self) -> dict[str, str]:
        """topic -> message type (``sensor_msgs/msg/Image``), ROS 1 and ROS 2 alike."""
        return dict(self._topics)

    def require_topic(self, topic: str, types: tuple[str, ...], what: str) -> str:
        """The topic's type, or an error listing the topics of that kind that the bag has."""
        if topic not in self._topics:
            have = sorted(t for t, kind in self._topics.items() if kind in types)
            listing = ", ".join(f"{t} ({self._topics[t]})" for t in have) or "none"
            raise BagError(f"{self.path}: no topic {topic!r}; {what} topics in the bag: {listing}")
        kind = self._topics[topic]
        if kind not in types:
            raise BagError(f"{self.path}: topic {topic!r} is {kind}, not {' or '.join(types)}")
        return kind

    def messages(self, topics):
        """Yield :class:`Message` of ``topics``, in log-time order, one at a time."""
        wanted = set(topics)
        if self._scan is not None:
            try:
                for topic, msgtype, stamp, raw in self._scan.messages(wanted):
                    yield Message(topic, msgtype, stamp, self._deserialize(raw, msgtype))
            except BagError:
                raise
            except Exception as error:  # a damaged record the scanner trips on: named, one line
                raise BagError(f"{self.path}: cannot read a record ({type(error).__name__}: {error})") from None
            if self._scan.stopped and self._scan.stopped != self.truncated:
                log.warning(f"{self.path}: {self._scan.stopped}")
            self.truncated = self._scan.stopped or self.truncated
            return
        with self._reader() as reader:
            connections = [c for c in reader.connections if c.topic in wanted]
            if not connections:
                return
            try:
                for connection, stamp, raw in reader.messages(connections=connections):
                    yield Message(connection.topic, connection.msgtype, stamp, reader.deserialize(raw, connection.msgtype))
            except Exception as error:  # a damaged chunk in an indexed bag
                if isinstance(error, BagError):
                    raise
                raise BagError(f"{self.path}: cannot read a message ({type(error).__name__}: {error})") from None

    def _deserialize(self, raw: bytes, msgtype: str):
        try:
            if self._scan is not None:
                return self._scan.deserialize(raw, msgtype)
            if self.kind == "ros1":
                return self.store.deserialize_ros1(raw, msgtype)
            return self.store.deserialize_cdr(raw, msgtype)
        except Exception as error:
            raise BagError(f"{self.path}: cannot decode a {msgtype} message ({error})") from None


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def frame_name(frame_id: str) -> str:
    """tf frame ids without ROS 1's leading slash."""
    return frame_id.lstrip("/")


# --- images --------------------------------------------------------------------------------------
_CHANNELS = {"mono8": 1, "8UC1": 1, "bgr8": 3, "rgb8": 3, "8UC3": 3, "bgra8": 4, "rgba8": 4, "8UC4": 4}
_TO_GRAY = {"bgr8": cv2.COLOR_BGR2GRAY, "8UC3": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY}
_TO_GRAY.update({"bgra8": cv2.COLOR_BGRA2GRAY, "8UC4": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY})
SUPPORTED_ENCODINGS = ("mono8", "bgr8", "rgb8", "bgra8", "rgba8", "mono16 (8-bit content only)")


def _check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise ValueError(f"image is {width}x{height} pixels")
    if width * height > max_pixels:
        raise ValueError(f"image is {width}x{height} pixels, more than features.max_image_pixels ({max_pixels})")


def raw_image_gray(msg, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """A ``sensor_msgs/Image`` as grayscale uint8 (``mono8``: a view of the message's data)."""
    encoding = str(msg.encoding)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    _check_pixels(width, height, max_pixels)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if encoding in ("mono16", "16UC1"):
        return _mono16_to_8(data, width, height, step, bool(msg.is_bigendian))
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise ValueError(f"image encoding {encoding!r} is not supported (supported: {', '.join(SUPPORTED_ENCODINGS)})")
    if step < width * channels or data.size < step * height:
        raise ValueError(f"{encoding} image {width}x{height}: step {step} and {data.size} bytes do not hold it")
    rows = data[: step * height].reshape(height, step)[:, : width * channels]
    if channels == 1:
        return rows
    return cv2.cvtColor(rows.reshape(height, width, channels), _TO_GRAY[encoding])


def _mono16_to_8(data: np.ndarray, width: int, height: int, step: int, big_endian: bool) -> np.ndarray:
    """16-bit images convert only when exactly: every value below 256, or every low byte zero (8 bits
    stored high); a real 16-bit image (a depth map, a 12-bit sensor) would lose depth, so it is refused."""
    if step < 2 * width or data.size < step * height:
        raise ValueError(f"mono16 image {width}x{height}: step {step} and {data.size} bytes do not hold it")
    rows = data[: step * height].reshape(height, step)[:, : 2 * width]
    values = np.ascontiguousarray(rows).view(">u2" if big_endian else "<u2").astype(np.uint16)
    if int(values.max(initial=0)) <= 255:
        return values.astype(np.uint8)
    if not np.any(values & 0xFF):
        return (values >> 8).astype(np.uint8)
    raise ValueError(
        "mono16 image has values above 255 that are not whole multiples of 256: it cannot be converted to 8 bits "
        "exactly (hierloc's features take 8-bit images); publish mono8, or scale it in the driver"
    )


def compressed_image_gray(msg, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` (JPEG, PNG) as grayscale uint8; its header size is checked
    before decoding, as an image file's is."""
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise ValueError(f"compressed depth images ({msg.format!r}) are not camera images")
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if data.size == 0:
        raise ValueError("empty compressed image")
    size = image_size_from_header(data[:65536].tobytes())
    if size is None:
        raise ValueError(f"compressed image format {msg.format!r}: not JPEG or PNG data")
    _check_pixels(size[0], size[1], max_pixels)
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"compressed image ({msg.format!r}) could not be decoded (truncated?)")
    return image


def image_gray(msg, msgtype: str, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return compressed_image_gray(msg, max_pixels)
    return raw_image_gray(msg, max_pixels)


def default_camera_info_topic(image_topic: str) -> str:
    """``/cam/image_raw`` and ``/cam/image_raw/compressed`` -> ``/cam/camera_info`` (ROS' naming)."""
    topic = image_topic.rstrip("/")
    if topic.endswith("/compressed"):
        topic = topic[: -len("/compressed")]
    parent = topic.rsplit("/", 1)[0]
    return f"{parent}/camera_info"


# --- intrinsics ----------------------------------------------------------------------------------
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")


@dataclass
class Undistorter:
    """One camera's undistortion, its OpenCV maps computed once: ``camera`` is the undistorted image's
    (hierloc pixels); ``maps`` is None for a camera without distortion (images pass untouched)."""

    camera: Camera
    maps: tuple[np.ndarray, np.ndarray] | None = None
    source: dict = field(default_factory=dict)  # the camera_info's K, D, model (for the map's metadata)

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        if self.maps is None:
            return gray
        return cv2.remap(gray, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def info_matrices(info) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """K, D, R, P of a CameraInfo (ROS 2 names them k, d, r, p; ROS 1 K, D, R, P)."""

    def get(name):
        return np.asarray(getattr(info, name) if hasattr(info, name) else getattr(info, name.upper()), dtype=np.float64)

    return get("k").reshape(3, 3), get("d").reshape(-1), get("r").reshape(3, 3), get("p").reshape(3, 4)


#: the largest distortion coefficient a camera_info may have: real lenses (plumb_bob, rational,
#: fisheye) stay within a few units; 1e3 and more is a broken calibration or a hostile message
MAX_DISTORTION_COEFFICIENT = 1000.0
#: the least share of the undistorted image whose pixels come from inside the camera's image
MIN_UNDISTORTED_COVERAGE = 0.5


def _map_coverage(map_xy: np.ndarray, width: int, height: int) -> float:
    """The share of an undistortion map's pixels (CV_16SC2: x, y) that sample inside the image."""
    x, y = map_xy[..., 0], map_xy[..., 1]
    return float(np.mean((x >= 0) & (x < width) & (y >= 0) & (y < height)))


def undistorter_from_camera_info(info, where: str) -> Undistorter:
    """The undistortion of a ``sensor_msgs/CameraInfo``; an error names the topic and the problem."""
    width, height = int(info.width), int(info.height)
    try:
        K, D, R, P = info_matrices(info)
    except ValueError as error:
        raise BagError(f"{where}: camera_info K, R or P has the wrong size ({error})") from None
    model = str(info.distortion_model)
    if width <= 0 or height <= 0:
        raise BagError(f"{where}: camera_info has no image size ({width}x{height})")
    for name, matrix in (("K", K), ("D", D), ("R", R), ("P", P)):
        if not np.isfinite(matrix).all():
            raise BagError(f"{where}: camera_info {name} is not finite: {matrix.tolist()}; refused (a NaN camera is no camera)")
    if D.size and np.abs(D).max() > MAX_DISTORTION_COEFFICIENT:
        raise BagError(
            f"{where}: camera_info distortion coefficient {float(D[np.abs(D).argmax()]):g} is absurd "
            f"(|D| <= {MAX_DISTORTION_COEFFICIENT:g} for a real lens); refused"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0) or abs(K[0, 1]) > 1e-9 or np.any(K[2] != [0, 0, 1]):
        raise BagError(f"{where}: camera_info K is not [[fx 0 cx] [0 fy cy] [0 0 1]] with fx, fy > 0: {K.tolist()}")
    if int(getattr(info, "binning_x", 0)) > 1 or int(getattr(info, "binning_y", 0)) > 1:
        raise BagError(f"{where}: camera_info with binning is not supported (binning {info.binning_x}x{info.binning_y})")
    distorted = bool(np.any(D != 0))
    if distorted and model not in DISTORTION_MODELS:
        raise BagError(f"{where}: distortion model {model!r} is not supported (supported: {', '.join(DISTORTION_MODELS)})")
    expected = {"plumb_bob": (4, 5), "rational_polynomial": (8,), "equidistant": (4,)}
    if distorted and D.size not in expected[model]:
        raise BagError(f"{where}: {model} takes {' or '.join(map(str, expected[model]))} coefficients, camera_info has {D.size}")
    # The undistorted image's camera: P (what image_proc's image_rect has) for a monocular camera.
    new_K = P[:, :3].copy() if np.allclose(R, np.eye(3), atol=1e-9) and P[0, 0] > 0 and P[1, 1] > 0 else K.copy()
    maps = None
    if distorted:
        if model == "equidistant":
            maps = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), new_K, (width, height), cv2.CV_16SC2)
        else:
            maps = cv2.initUndistortRectifyMap(K, D, None, new_K, (width, height), cv2.CV_16SC2)
        coverage = _map_coverage(maps[0], width, height)
        if coverage < MIN_UNDISTORTED_COVERAGE:
            raise BagError(
                f"{where}: camera_info distortion {model} {D.tolist()} maps {100 * coverage:.0f}% of the undistorted image inside "
                f"the camera's (at least {100 * MIN_UNDISTORTED_COVERAGE:.0f}% for a real lens); refused as absurd"
            )
    else:
        new_K = K
    # ROS (OpenCV) pixel centres: the top-left pixel's at 0; hierloc's (COLMAP's) at 0.5.
    params = (float(new_K[0, 0]), float(new_K[1, 1]), float(new_K[0, 2]) + 0.5, float(new_K[1, 2]) + 0.5)
    camera = Camera("PINHOLE", width, height, params)
    return Undistorter(camera, maps, {"model": model, "K": K.tolist(), "D": D.tolist(), "P": P.tolist(), "width": width, "height": height})


# --- poses ---------------------------------------------------------------------------------------
def _slerp(q0: np.ndarray, q1: np.ndarray, weight: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (any order of components), the short way round."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: linear, normalised (slerp's formula divides by ~0)
        q = q0 + weight * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - weight) * theta) * q0 + np.sin(weight * theta) * q1) / np.sin(theta)


class PoseTrack:
    """Samples of one moving transform (stamps in ns; translation; quaternion x, y, z, w as ROS),
    interpolated at a stamp only between two samples at most ``max_gap`` seconds apart."""

    def __init__(self):
        self._stamps: list[int] = []
        self._values: list[np.ndarray] = []  # 7: tx ty tz qx qy qz qw
        self._arrays = None

    def add(self, stamp: int, translation, quaternion_xyzw) -> None:
        q = np.asarray(quaternion_xyzw, dtype=np.float64)
        norm = np.linalg.norm(q)
        if not np.isfinite(norm) or norm < 1e-9 or not np.all(np.isfinite(translation)):
            return
        self._stamps.append(int(stamp))
        self._values.append(np.concatenate([np.asarray(translation, dtype=np.float64), q / norm]))
        self._arrays = None

    def __len__(self) -> int:
        return len(self._stamps)

    def _sorted(self):
        if self._arrays is None:
            stamps = np.asarray(self._stamps, dtype=np.int64)
            order = np.argsort(stamps, kind="stable")  # tf may arrive out of order: several publishers
            self._arrays = (stamps[order], np.asarray(self._values).reshape(-1, 7)[order])
        return self._arrays

    def span(self) -> tuple[float, float]:
        stamps, _ = self._sorted()
        return stamps[0] / 1e9, stamps[-1] / 1e9

    def at(self, stamp: int, max_gap_s: float) -> tuple[np.ndarray | None, str]:
        """(4x4 transform, "") or (None, why not)."""
        stamps, values = self._sorted()
        if not len(stamps):
            return None, "no samples"
        right = int(np.searchsorted(stamps, stamp, side="left"))
        if right < len(stamps) and stamps[right] == stamp:
            return _matrix(values[right]), ""
        if right == 0 or right == len(stamps):
            side = "before the first" if right == 0 else "after the last"
            return None, f"{side} pose ({stamps[0] / 1e9:.3f}-{stamps[-1] / 1e9:.3f} s)"
        t0, t1 = stamps[right - 1], stamps[right]
        gap = (t1 - t0) / 1e9
        if gap > max_gap_s:
            return None, f"poses {gap:.3f} s apart around it (more than --max-pose-gap {max_gap_s:g} s)"
        weight = (stamp - t0) / (t1 - t0)
        v0, v1 = values[right - 1], values[right]
        translation = (1 - weight) * v0[:3] + weight * v1[:3]
        return _matrix(np.concatenate([translation, _slerp(v0[3:], v1[3:], weight)])), ""


def _matrix(value: np.ndarray) -> np.ndarray:
    qx, qy, qz, qw = value[3:]
    return pose_matrix(qvec_to_rotmat([qw, qx, qy, qz]), value[:3])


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


#: the longest gap poses are interpolated across: beyond a minute an interpolation is a guess
MAX_POSE_GAP_S = 60.0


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


# --- frames: images with their camera and pose ---------------------------------------------------
@dataclass
class BagFrame:
    index: int  # the message's position on the image topic (0, 1, ...)
    stamp_ns: int  # header stamp
    image: np.ndarray | None  # grayscale uint8, undistorted; None with ``problem``
    camera: Camera | None
    world_from_camera: np.ndarray | None = None  # None: no pose asked for, or none at the stamp (``problem``)
    problem: str = ""
    message: Message | None = None  # a lazy frame's message, until :meth:`BagFrames.decode`
    undistorter: Undistorter | None = None  # its camera_info's (None with a fixed --camera)

    @property
    def stamp(self) -> float:
        return self.stamp_ns / 1e9

    @property
    def name(self) -> str:
        """``SECONDS.NANOSECONDS.png``: the stamp, as TUM names images."""
        return f"{self.stamp_ns // 1_000_000_000}.{self.stamp_ns % 1_000_000_000:09d}.png"


class BagFrames:
    """The frames of one image topic, streamed (iterate once per pass). ``camera``: intrinsics for
    every image (``--camera``; OpenCV distortion then stays with the camera, as for image folders),
    else the camera_info topic's (undistorted here). ``poses``: a :class:`PoseSpec` (``None``: no
    poses). ``lazy``: frames come without their image, decoded by :meth:`decode` when wanted (map
    building decodes its keyframes only). ``stats`` counts the frames and why any was skipped."""

    def __init__(
        self,
        bag: Bag | str | os.PathLike,
        image_topic: str,
        camera_info_topic: str | None = None,
        camera: Camera | None = None,
        poses: PoseSpec | str | None = None,
        max_pose_gap: float = DEFAULT_MAX_POSE_GAP_S,
        extrinsics: np.ndarray | None = None,
        max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
        lazy: bool = False,
    ):
        self.lazy = lazy
        self.bag = bag if isinstance(bag, Bag) else Bag(bag)
        self.image_topic = image_topic
        self.image_type = self.bag.require_topic(image_topic, IMAGE_TYPES, "image")
        self.max_pixels = max_pixels
        self.fixed_camera = camera
        self.camera_info_topic = None
        self.undistorters: list[tuple[int, Undistorter]] = []  # (first stamp, undistorter), one per distinct camera_info seen
        if camera is None:
            topic = camera_info_topic or default_camera_info_topic(image_topic)
            if topic not in self.bag.topics:
                infos = sorted(t for t, kind in self.bag.topics.items() if kind == CAMERA_INFO_TYPE)
                raise BagError(
                    f"{self.bag.path}: no camera_info topic {topic!r} for {image_topic} and no --camera/--calibration: "
                    f"give --camera-info-topic (camera_info topics in the bag: {', '.join(infos) or 'none'}) or --camera"
                )
            self.bag.require_topic(topic, (CAMERA_INFO_TYPE,), "camera_info")
            self.camera_info_topic = topic
            self._read_camera_info()
        if isinstance(poses, str):
            poses = PoseSpec.parse(poses)
        self.poses = PoseSource(self.bag, poses, max_pose_gap, extrinsics) if poses is not None else None
        self.stats = {"images": 0, "frames": 0, "skipped_no_pose": 0, "skipped_bad_image": 0}

    def _undistorter(self, info) -> Undistorter:
        """The undistortion of a camera_info message, made once per distinct camera."""
        key = (int(info.width), int(info.height), str(info.distortion_model), *(m.tobytes() for m in info_matrices(info)))
        if key not in self._by_camera_info:
            self._by_camera_info[key] = undistorter_from_camera_info(info, f"{self.bag.path}: {self.camera_info_topic}")
            self.undistorters.append((stamp_ns(info.header), self._by_camera_info[key]))
            if len(self.undistorters) > 1:
                log.warning(
                    f"{self.bag.path}: {self.camera_info_topic}: the intrinsics change at {stamp_ns(info.header) / 1e9:.3f} s; "
                    "each image takes the latest camera_info before it"
                )
        return self._by_camera_info[key]

    def _read_camera_info(self) -> None:
        """The first camera_info (the frames' camera before any image): the rest come with the images."""
        self._by_camera_info: dict = {}
        for message in self.bag.messages([self.camera_info_topic]):
            self._first = self._undistorter(message.data)
            break
        else:
            raise BagError(f"{self.bag.path}: {self.camera_info_topic}: the topic has no message: give --camera or --calibration")

    @property
    def camera(self) -> Camera:
        """The frames' camera (the first camera_info's when it changes)."""
        return self.fixed_camera if self.fixed_camera is not None else self._first.camera

    def __iter__(self):
        """One pass over the image topic and its camera_info, in log order: each image takes the
        latest camera_info received before it (the first one for images before any)."""
        previous = None
        self.stats = {"images": 0, "frames": 0, "skipped_no_pose": 0, "skipped_bad_image": 0}
        current = self._first if self.fixed_camera is None else None
        topics = [self.image_topic] + ([self.camera_info_topic] if self.camera_info_topic else [])
        index = 0
        for message in self.bag.messages(topics):
            if message.topic != self.image_topic:
                current = self._undistorter(message.data)
                continue
            stamp = stamp_ns(message.data.header)
            if previous is not None and stamp == previous:
                raise BagError(
                    f"{self.bag.path}: {self.image_topic}: message {index} has the header stamp {stamp / 1e9:.9f} s of the image "
                    "before it (duplicate stamps: a frame recorded twice, or a driver that does not stamp); refused"
                )
            if previous is not None and stamp < previous:
                raise BagError(
                    f"{self.bag.path}: {self.image_topic}: message {index} has header stamp {stamp / 1e9:.9f} s, "
                    f"before the previous image's {previous / 1e9:.9f} s (stamps going backwards)"
                )
            previous = stamp
            self.stats["images"] += 1
            yield self._frame(index, stamp, message, current)
            index += 1

    def _frame(self, index: int, stamp: int, message: Message, undistorter: Undistorter | None) -> BagFrame:
        world_from_camera = None
        if self.poses is not None:
            world_from_camera, why = self.poses.world_from_camera(stamp)
            if world_from_camera is None:
                self.stats["skipped_no_pose"] += 1
                return BagFrame(index, stamp, None, None, None, f"no pose: {why}")
        camera = self.fixed_camera if undistorter is None else undistorter.camera
        frame = BagFrame(index, stamp, None, camera, world_from_camera, message=message, undistorter=undistorter)
        return frame if self.lazy else self.decode(frame)

    def decode(self, frame: BagFrame) -> BagFrame:
        """The frame's image, decoded and undistorted (``lazy`` frames: only those that are wanted)."""
        message, frame.message = frame.message, None
        if message is None:
            return frame
        problem = ""
        try:
            gray = image_gray(message.data, message.msgtype, self.max_pixels)
            size = (gray.shape[1], gray.shape[0])
            if self.fixed_camera is None:
                camera = frame.camera
                if size != (camera.width, camera.height):
                    raise BagError(
                        f"{self.bag.path}: {self.image_topic}: message {frame.index} is {size[0]}x{size[1]} "
                        f"but {self.camera_info_topic} says {camera.width}x{camera.height}"
                    )
                gray = frame.undistorter(gray)
            elif size != (frame.camera.width, frame.camera.height):
                problem = f"image is {size[0]}x{size[1]} but the camera says {frame.camera.width}x{frame.camera.height}"
        except BagError:
            raise
        except (ValueError, cv2.error) as error:
            problem = f"bad image: {error}"
        if problem:
            self.stats["skipped_bad_image"] += 1
            frame.problem = problem
            return frame
        self.stats["frames"] += 1
        frame.image = gray
        return frame
