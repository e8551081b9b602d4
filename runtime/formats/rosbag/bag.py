"""A ROS 1 or ROS 2 bag opened with ``rosbags`` (the ``[ros]`` extra): its kind, its topics, its
messages streamed in time order, and the header helpers."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ...log import get_logger
from ..bagscan import BagError

log = get_logger("rosbag")


IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"


TF_TYPE = "tf2_msgs/msg/TFMessage"


POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")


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
        from ..bagscan import BagScan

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
