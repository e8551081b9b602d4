"""Odometry input for a stream (issue 19, item 6): the robot's own motion estimate as the tracker's
prediction, in place of the constant-velocity model.

``hierloc serve --odometry unix:PATH`` binds a Unix datagram socket at PATH; the robot's odometry
(wheel odometry, a VIO, a ROS 2 node forwarding ``nav_msgs/Odometry``) sends one datagram per
measurement, a JSON object (UTF-8, at most ``MAX_DATAGRAM_BYTES``)::

    {"schema": "hierloc-odometry", "version": 1, "stamp": 1700000000.125,
     "translation": [tx, ty, tz], "quaternion_wxyz": [w, x, y, z]}

``stamp``: seconds on the clock the camera frames are stamped with (``capture_time``,
CLOCK_REALTIME); ``translation`` / ``quaternion_wxyz``: the **camera's** motion since the
previous datagram, as the pose of the camera now in the camera frame of the previous datagram
(``previous_from_current``, metres, Hamilton quaternion; hierloc's axes: x right, y down, z
forward). The first datagram's motion is ignored (it starts the chain). Stamps must increase; a
datagram that is not valid JSON of this schema, has a stamp not after the last one, or a
non-finite or zero-length quaternion is dropped, counted and logged (the first ones, then one in
a hundred). The chain of motions is kept for the last ``max_age_s`` seconds.

:meth:`OdometryTrack.relative` gives the camera's motion between two stamps
(``camera_at_t0_from_camera_at_t1``), interpolated between measurements (position linearly,
rotation along the shortest arc); None when either stamp is outside what was received (the
tracker then predicts from its constant-velocity model).
"""

from __future__ import annotations

import json
import math
import os
import socket
import stat
import threading
from bisect import bisect_left
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from ..geometry import invert_pose, pose_matrix, qvec_to_rotmat
from ..log import get_logger

log = get_logger("odometry")

SCHEMA = "hierloc-odometry"
#: a pose hint on the same socket (issue 29): the camera's pose in the map, world_from_camera
HINT_SCHEMA = "hierloc-pose-hint"
VERSION = 1
MAX_DATAGRAM_BYTES = 4096
#: how far past the newest measurement (seconds) a stamp may be and still be predicted from it
EXTRAPOLATE_S = 0.05


class OdometryError(ValueError):
    """A bad ``--odometry`` argument, or a datagram that is not an odometry measurement."""


def parse_measurement(data: bytes) -> tuple[float, np.ndarray]:
    """``(stamp, previous_from_current 4x4)`` of one datagram, or OdometryError naming the problem."""
    if len(data) > MAX_DATAGRAM_BYTES:
        raise OdometryError(f"datagram of {len(data)} bytes (> {MAX_DATAGRAM_BYTES})")
    try:
        message = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise OdometryError(f"not a JSON object ({error})") from None
    if not isinstance(message, dict) or message.get("schema") != SCHEMA or message.get("version") != VERSION:
        raise OdometryError(f'not a {SCHEMA} version {VERSION} message (needs "schema": "{SCHEMA}", "version": {VERSION})')
    try:
        stamp = float(message["stamp"])
        translation = np.array([float(v) for v in message["translation"]], dtype=np.float64)
        quaternion = np.array([float(v) for v in message["quaternion_wxyz"]], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as error:
        raise OdometryError(f"needs stamp, translation [3] and quaternion_wxyz [4] as numbers ({error!r})") from None
    if translation.shape != (3,) or quaternion.shape != (4,):
        raise OdometryError(f"translation needs 3 numbers and quaternion_wxyz 4, got {translation.size} and {quaternion.size}")
    norm = float(np.linalg.norm(quaternion))
    if not (math.isfinite(stamp) and np.isfinite(translation).all() and math.isfinite(norm) and norm > 1e-9):
        raise OdometryError("stamp, translation and quaternion must be finite, the quaternion non-zero")
    return stamp, pose_matrix(qvec_to_rotmat(quaternion / norm), translation)


def parse_message(data: bytes) -> tuple[str, float, np.ndarray]:
    """``("odometry" | "pose_hint", stamp, 4x4)``: a measurement (:func:`parse_measurement`) or a pose
    hint, the same fields with ``"schema": "hierloc-pose-hint"`` and the pose world_from_camera (the
    camera in the map), which the tracker starts from (:meth:`hierloc.stream.tracking.Tracker.set_initial_pose`)."""
    try:
        message = json.loads(data.decode("utf-8")) if len(data) <= MAX_DATAGRAM_BYTES else None
    except (UnicodeDecodeError, json.JSONDecodeError):
        message = None
    if isinstance(message, dict) and message.get("schema") == HINT_SCHEMA:
        text = json.dumps({**message, "schema": SCHEMA}).encode()  # the same fields, checked by one parser
        stamp, pose = parse_measurement(text)
        return "pose_hint", stamp, pose
    stamp, pose = parse_measurement(data)
    return "odometry", stamp, pose


def parse_initial_pose(text: str) -> np.ndarray:
    """``serve --initial-pose``: 16 numbers (world_from_camera, 4x4 row-major) or 7 (``tx ty tz qw qx
    qy qz``: the camera centre in the map and its Hamilton quaternion), spaces or commas between."""
    fields = str(text).replace(",", " ").split()
    try:
        values = np.array([float(v) for v in fields], dtype=np.float64)
    except ValueError:
        raise ValueError(f"--initial-pose {text!r}: not numbers") from None
    if not np.isfinite(values).all():
        raise ValueError(f"--initial-pose {text!r}: not finite")
    if len(values) == 16:
        pose = values.reshape(4, 4)
        rotation = pose[:3, :3]
        if not np.allclose(pose[3], [0, 0, 0, 1]) or np.abs(rotation.T @ rotation - np.eye(3)).max() > 1e-5 or np.linalg.det(rotation) < 0:
            raise ValueError(f"--initial-pose {text!r}: not a rigid 4x4 pose (last row 0 0 0 1, a rotation)")
        return pose
    if len(values) == 7:
        norm = float(np.linalg.norm(values[3:]))
        if norm < 1e-9:
            raise ValueError(f"--initial-pose {text!r}: the quaternion is zero")
        return pose_matrix(qvec_to_rotmat(values[3:] / norm), values[:3])
    raise ValueError(f"--initial-pose {text!r}: give 16 numbers (a 4x4 world_from_camera) or 7 (tx ty tz qw qx qy qz), got {len(values)}")


def _interpolate(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    turn, _ = cv2.Rodrigues(T0[:3, :3].T @ T1[:3, :3])
    step, _ = cv2.Rodrigues(turn * s)
    return pose_matrix(T0[:3, :3] @ step, T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3]))


class OdometryTrack:
    """The chain of received motions as ``odom_from_camera`` poses at their stamps (thread-safe)."""

    def __init__(self, max_age_s: float = 30.0):
        self.max_age_s = float(max_age_s)
        self._stamps: deque[float] = deque()
        self._poses: deque[np.ndarray] = deque()
        self._lock = threading.Lock()
        self.received = 0
        self.rejected = 0
        self._hint: tuple[np.ndarray, float] | None = None

    def set_pose_hint(self, stamp: float, world_from_camera: np.ndarray) -> None:
        """Keep the newest pose hint until the tracker takes it."""
        with self._lock:
            self._hint = (np.asarray(world_from_camera, dtype=np.float64), float(stamp))

    def take_pose_hint(self) -> tuple[np.ndarray, float] | None:
        """The pose hint received since the last call, once (``(world_from_camera, stamp)``), or None."""
        with self._lock:
            hint, self._hint = self._hint, None
        return hint

    def add(self, stamp: float, previous_from_current: np.ndarray) -> None:
        """Append one measurement; raises OdometryError for a stamp not after the last one."""
        with self._lock:
            if self._stamps and stamp <= self._stamps[-1]:
                raise OdometryError(f"stamp {stamp:.6f} is not after the last one ({self._stamps[-1]:.6f})")
            pose = np.eye(4) if not self._poses else self._poses[-1] @ previous_from_current
            self._stamps.append(float(stamp))
            self._poses.append(pose)
            while self._stamps and self._stamps[0] < stamp - self.max_age_s:
                self._stamps.popleft()
                self._poses.popleft()
            self.received += 1

    def _at(self, stamp: float) -> np.ndarray | None:
        stamps = self._stamps
        if not stamps or stamp < stamps[0] or stamp > stamps[-1] + EXTRAPOLATE_S:
            return None
        if stamp >= stamps[-1]:
            return self._poses[-1]
        i = bisect_left(stamps, stamp)
        if stamps[i] == stamp:
            return self._poses[i]
        s = (stamp - stamps[i - 1]) / (stamps[i] - stamps[i - 1])
        return _interpolate(self._poses[i - 1], self._poses[i], s)

    def relative(self, t0: float, t1: float) -> np.ndarray | None:
        """``camera_at_t0_from_camera_at_t1`` (4x4), or None outside the received stamps."""
        with self._lock:
            a, b = self._at(float(t0)), self._at(float(t1))
        if a is None or b is None:
            return None
        return invert_pose(a) @ b


class OdometryInput(OdometryTrack):
    """``unix:PATH``: a datagram socket bound at PATH, read by a daemon thread into the track."""

    def __init__(self, path, max_age_s: float = 30.0):
        super().__init__(max_age_s)
        self.path = Path(path)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise OdometryError(f"--odometry unix:{self.path}: the path exists and is not a socket; refusing to replace it")
            self.path.unlink()  # a stale socket of a previous run
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self._socket.bind(str(self.path))
        except OSError as error:
            self._socket.close()
            raise OdometryError(f"--odometry unix:{self.path}: cannot bind ({error.strerror or error})") from None
        self._socket.settimeout(0.2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="hierloc-odometry", daemon=True)
        self._thread.start()
        self.status = f"odometry from unix:{self.path}"

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._socket.recv(MAX_DATAGRAM_BYTES + 1)
            except TimeoutError:
                continue
            except OSError:
                break
            try:
                kind, stamp, pose = parse_message(data)
                if kind == "pose_hint":
                    self.set_pose_hint(stamp, pose)
                    log.info("pose hint received (stamp %.3f)", stamp)
                else:
                    self.add(stamp, pose)
            except OdometryError as error:
                self.rejected += 1
                if self.rejected <= 10 or self.rejected % 100 == 0:
                    log.warning(f"odometry datagram dropped: {error} ({self.rejected} so far)")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._socket.close()
        try:
            self.path.unlink()
        except OSError:
            pass


def open_odometry(spec: str) -> OdometryInput:
    """``unix:PATH`` -> an :class:`OdometryInput`; anything else: OdometryError with the forms known."""
    if not isinstance(spec, str) or not spec.startswith("unix:") or len(spec) <= len("unix:"):
        raise OdometryError(f"--odometry {spec!r}: use unix:PATH (a datagram socket hierloc binds; see hierloc.serve.odometry)")
    return OdometryInput(spec[len("unix:") :])
