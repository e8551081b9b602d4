"""Writing image bags with rosbags' writers (issue 20): what the tests and ``hierloc-bench recording``
lay down from a dataset folder (images, camera_info, tf, pose topics), ROS 1 and ROS 2 (SQLite, MCAP).
Stamps are in nanoseconds; messages are built from the typestore of the bag's ROS version."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import rotmat_to_qvec
from .rosbag import require_rosbags, ros1_typestore


class BagWriter:
    """A bag: ``kind`` is ``ros1`` (PATH.bag), ``sqlite3`` or ``mcap`` (a ROS 2
    folder). Messages are built from the typestore of the bag's ROS version; stamps in ns."""

    def __init__(self, path, kind: str):
        require_rosbags()
        from rosbags.typesys import Stores, get_typestore

        self.kind, self.path = kind, Path(path)
        self.store = ros1_typestore() if kind == "ros1" else get_typestore(Stores.ROS2_HUMBLE)
        self.types = self.store.types
        if kind == "ros1":
            from rosbags.rosbag1 import Writer

            self.writer = Writer(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(self.path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.connections = {}

    def _write(self, topic: str, msgtype: str, stamp: int, message) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        raw = self.store.serialize_ros1(message, msgtype) if self.kind == "ros1" else self.store.serialize_cdr(message, msgtype)
        self.writer.write(self.connections[topic], int(stamp), raw)

    def header(self, stamp: int, frame_id: str = ""):
        time = self.types["builtin_interfaces/msg/Time"](sec=int(stamp // 10**9), nanosec=int(stamp % 10**9))
        if self.kind == "ros1":
            return self.types["std_msgs/msg/Header"](seq=0, stamp=time, frame_id=frame_id)
        return self.types["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)

    def image(self, topic: str, stamp: int, pixels: np.ndarray, encoding: str = "mono8", frame_id: str = "camera_optical", log_time=None):
        pixels = np.ascontiguousarray(pixels)
        height, width = pixels.shape[:2]
        step = pixels.strides[0]
        message = self.types["sensor_msgs/msg/Image"](
            header=self.header(stamp, frame_id),
            height=height,
            width=width,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=pixels.view(np.uint8).reshape(-1),
        )
        self._write(topic, "sensor_msgs/msg/Image", stamp if log_time is None else log_time, message)

    def compressed(self, topic: str, stamp: int, data: bytes, fmt: str = "jpeg", frame_id: str = "camera_optical"):
        message = self.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp, frame_id), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
        )
        self._write(topic, "sensor_msgs/msg/CompressedImage", stamp, message)

    def camera_info(self, topic: str, stamp: int, width: int, height: int, K, D=(), model: str = "plumb_bob", P=None):
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        P = np.column_stack([K, np.zeros(3)]) if P is None else np.asarray(P, dtype=np.float64).reshape(3, 4)
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        fields = dict(
            header=self.header(stamp, "camera_optical"),
            height=height,
            width=width,
            distortion_model=model,
            binning_x=0,
            binning_y=0,
            roi=roi,
        )
        names = ("D", "K", "R", "P") if self.kind == "ros1" else ("d", "k", "r", "p")
        values = (np.asarray(D, dtype=np.float64), K.reshape(-1), np.eye(3).reshape(-1), P.reshape(-1))
        fields.update(dict(zip(names, values)))
        self._write(topic, "sensor_msgs/msg/CameraInfo", stamp, self.types["sensor_msgs/msg/CameraInfo"](**fields))

    def _transform(self, stamp: int, parent: str, child: str, T: np.ndarray):
        w, x, y, z = rotmat_to_qvec(T[:3, :3])
        t = T[:3, 3]
        transform = self.types["geometry_msgs/msg/Transform"](
            translation=self.types["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=self.types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)),
        )
        return self.types["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent), child_frame_id=child, transform=transform
        )

    def tf(self, stamp: int, parent: str, child: str, T: np.ndarray, static: bool = False):
        message = self.types["tf2_msgs/msg/TFMessage"](transforms=[self._transform(stamp, parent, child, T)])
        self._write("/tf_static" if static else "/tf", "tf2_msgs/msg/TFMessage", stamp, message)

    def pose_stamped(self, topic: str, stamp: int, frame: str, T: np.ndarray):
        w, x, y, z = rotmat_to_qvec(T[:3, :3])
        pose = self.types["geometry_msgs/msg/Pose"](
            position=self.types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self.types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)),
        )
        message = self.types["geometry_msgs/msg/PoseStamped"](header=self.header(stamp, frame), pose=pose)
        self._write(topic, "geometry_msgs/msg/PoseStamped", stamp, message)

    def odometry(self, topic: str, stamp: int, frame: str, child: str, T: np.ndarray):
        w, x, y, z = rotmat_to_qvec(T[:3, :3])
        types = self.types
        pose = types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)),
        )
        zero = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        message = types["nav_msgs/msg/Odometry"](
            header=self.header(stamp, frame),
            child_frame_id=child,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
            ),
        )
        self._write(topic, "nav_msgs/msg/Odometry", stamp, message)

    def close(self) -> Path:
        self.writer.close()
        return self.path


def write_drive(path, kind: str, frames, body_from_camera: np.ndarray, compressed: bool = False, topic: str = "/cam/image_raw") -> Path:
    """A recording of ``frames`` ``[(image path, world_from_camera, Camera, stamp ns)]`` as a robot
    writes it: each image (raw ``mono8``, or its file's bytes as a CompressedImage) with its
    camera_info (ROS pixel convention: the principal point 0.5 less than hierloc's), tf ``map ->
    base_link`` at each image stamp and a static ``base_link -> camera_optical`` extrinsic."""
    from ..geometry import invert_pose
    from ..images import read_image

    writer = BagWriter(path, kind)
    info_topic = topic.rsplit("/", 1)[0] + "/camera_info"
    first = frames[0][3]
    writer.tf(first, "base_link", "camera_optical", body_from_camera, static=True)
    for image_path, world_from_camera, camera, stamp in frames:
        writer.tf(stamp, "map", "base_link", world_from_camera @ invert_pose(body_from_camera))
        K = camera.K.copy()
        K[:2, 2] -= 0.5
        writer.camera_info(info_topic, stamp, camera.width, camera.height, K)
        image_path = Path(image_path)
        if compressed:
            fmt = "jpeg" if image_path.suffix.lower() in (".jpg", ".jpeg") else "png"
            writer.compressed(topic + "/compressed", stamp, image_path.read_bytes(), fmt)
        else:
            writer.image(topic, stamp, read_image(image_path), "mono8")
    return writer.close()
