"""Poses written back into a bag (``hierloc replay --bag ... --out-bag OUT``, issue 20), so a team opens
its run in its own tools (rviz, Foxglove, rosbag play).

Each localized frame becomes a ``geometry_msgs/PoseWithCovarianceStamped`` on ``/hierloc/pose``
(``header.stamp`` = the image's stamp, ``header.frame_id`` = the map's frame, ``map`` unless the
ground truth named another), the pose is ``world_from_camera`` of the camera's optical frame, and
the covariance hierloc's 6x6 (x, y, z, rotation about the map's X, Y, Z: ROS' fixed-axis order);
a pose without a covariance gets -1 as its first element (ROS' "unknown"). With ``tf`` also a
``tf2_msgs/TFMessage`` on ``/tf``: ``FRAME -> hierloc/camera_optical``. Failed frames write nothing.

``OUT`` ending in ``.bag`` is a ROS 1 bag, otherwise a ROS 2 bag folder (MCAP; SQLite with
``storage="sqlite3"``). The bag is written under a temporary name beside ``OUT`` (``OUT.partial``)
and renamed when it is complete; an existing ``OUT`` is refused.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from ..geometry import rotmat_to_qvec
from .rosbag import BagError, require_rosbags, ros1_typestore

POSE_TOPIC = "/hierloc/pose"
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_CHILD = "hierloc/camera_optical"


class PoseBagWriter:
    def __init__(self, path, frame_id: str = "map", tf: bool = False, topic: str = POSE_TOPIC, storage: str = "mcap"):
        require_rosbags()
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"--out-bag {self.path}: exists already; give a new path")
        if not self.path.parent.is_dir():
            raise BagError(f"--out-bag {self.path}: folder {self.path.parent} not found")
        self.ros1 = self.path.suffix == ".bag"
        self.frame_id, self.topic, self.tf = frame_id, topic, tf
        self.temp = self.path.with_name(f"{self.path.stem}.partial.bag" if self.ros1 else f"{self.path.name}.partial")
        if self.temp.exists():
            shutil.rmtree(self.temp) if self.temp.is_dir() else self.temp.unlink()
        self.store = ros1_typestore() if self.ros1 else get_typestore(Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(self.temp)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
            self.writer = Writer(self.temp, version=9, storage_plugin=plugin)
        self.writer.open()
        self.pose_connection = self.writer.add_connection(topic, POSE_TYPE, typestore=self.store)
        self.tf_connection = self.writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=self.store) if tf else None
        self.written = 0
        self._seq = 0

    def _serialize(self, message, msgtype: str) -> bytes:
        if self.ros1:
            return self.store.serialize_ros1(message, msgtype)
        return self.store.serialize_cdr(message, msgtype)

    def _header(self, stamp_ns: int, frame_id: str):
        types = self.store.types
        stamp = types["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
        if self.ros1:
            self._seq += 1
            return types["std_msgs/msg/Header"](seq=self._seq, stamp=stamp, frame_id=frame_id)
        return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def write(self, record: dict, stamp_ns: int) -> None:
        """The record's pose (nothing for a failed frame)."""
        if not record.get("success") or record.get("world_from_camera") is None:
            return
        types = self.store.types
        T = np.asarray(record["world_from_camera"], dtype=np.float64)
        w, x, y, z = rotmat_to_qvec(T[:3, :3])
        point = types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
        orientation = types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w))
        covariance = np.zeros(36, dtype=np.float64)
        if record.get("covariance") is not None:
            covariance[:] = np.asarray(record["covariance"], dtype=np.float64).reshape(36)
        else:
            covariance[0] = -1.0
        pose = types["geometry_msgs/msg/PoseWithCovariance"](
            pose=types["geometry_msgs/msg/Pose"](position=point, orientation=orientation), covariance=covariance
        )
        message = types[POSE_TYPE](header=self._header(stamp_ns, self.frame_id), pose=pose)
        self.writer.write(self.pose_connection, int(stamp_ns), self._serialize(message, POSE_TYPE))
        if self.tf_connection is not None:
            translation = types["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
            transform = types["geometry_msgs/msg/Transform"](translation=translation, rotation=orientation)
            stamped = types["geometry_msgs/msg/TransformStamped"](
                header=self._header(stamp_ns, self.frame_id), child_frame_id=TF_CHILD, transform=transform
            )
            tf_message = types["tf2_msgs/msg/TFMessage"](transforms=[stamped])
            self.writer.write(self.tf_connection, int(stamp_ns), self._serialize(tf_message, "tf2_msgs/msg/TFMessage"))
        self.written += 1

    def close(self) -> Path:
        self.writer.close()
        if self.path.exists():
            raise BagError(f"--out-bag {self.path}: appeared while the replay ran; the poses are in {self.temp}")
        os.replace(self.temp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self.writer.close()
        except Exception:  # a writer that failed mid-write: its temporary output goes anyway
            pass
        if self.temp.exists():
            shutil.rmtree(self.temp, ignore_errors=True) if self.temp.is_dir() else self.temp.unlink()
