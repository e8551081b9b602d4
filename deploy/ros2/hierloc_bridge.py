#!/usr/bin/env python3
"""hierloc -> ROS 2: read hierloc's pose records from a unix datagram socket and publish them.

Publishes ``geometry_msgs/msg/PoseWithCovarianceStamped`` on ``hierloc/pose`` with
``header.frame_id = "map"`` and ``header.stamp`` = the frame's capture time, as a global
localizer does (REP 105: ``map`` is the world-fixed frame; Isaac ROS visual global localization
and rtabmap's ``localization_pose`` publish this message in ``map``). The pose is hierloc's
``world_from_camera``: the camera's optical frame (x right, y down, z forward, REP 103's
``*_optical_frame``) in the map. With ``publish_tf:=true`` it also broadcasts the transform
``map -> camera_frame`` (default ``camera_optical_frame``); leave it off when another node owns
the ``map -> odom`` transform, since a frame can have only one parent in the TF tree.

Failed frames are not published (a consumer would otherwise fuse a pose that does not exist);
their count is logged.

Run it with the robot's ROS 2 install (rclpy is not installable with pip)::

    source /opt/ros/humble/setup.bash
    python3 hierloc_bridge.py --ros-args -p socket:=/run/hierloc/pose.sock -p publish_tf:=true
    # and hierloc serve ... --output unix:/run/hierloc/pose.sock

The bridge binds the socket (the service only sends to it): start it before or after the
service; records sent while it is down are lost (the JSON-lines output keeps them all).

:func:`record_to_message_fields` (record -> message fields) is pure Python and tested without ROS.
"""

from __future__ import annotations

import json
import math
import os
import socket

SCHEMA = 1


def stamp_of(seconds: float) -> tuple[int, int]:
    """time.time() seconds -> (sec, nanosec) of a builtin_interfaces/Time. Records carry
    microseconds (a double holds about 0.2 us at today's epoch), so nanosec is a multiple of 1000."""
    microseconds = int(round(float(seconds) * 1e6))
    return microseconds // 1_000_000, (microseconds % 1_000_000) * 1000


def record_to_message_fields(record: dict, frame_id: str = "map") -> dict | None:
    """A hierloc schema-1 record -> the fields of a PoseWithCovarianceStamped, or None when the
    record carries no pose (a failed frame) or a pose a stream has not confirmed (``consistent:
    false``: a relocalization not confirmed yet, or off the motion model; ``null``, a frame
    localized on its own, is published). Raises ValueError on a record of another schema.

    ROS orders a quaternion (x, y, z, w); hierloc (w, x, y, z). The covariance is row-major,
    36 floats, (x, y, z, rotation about X, about Y, about Z) in the header frame: hierloc's order
    and frame already. A pose without a covariance gets -1 in the first element, ROS' marker
    for "unknown" (sensor_msgs convention) rather than zeros, which would claim certainty.
    """
    if not isinstance(record, dict) or record.get("schema") != SCHEMA:
        raise ValueError(f"not a hierloc schema-{SCHEMA} record (schema {record.get('schema') if isinstance(record, dict) else None!r})")
    if not record.get("success") or record.get("quaternion_wxyz") is None or record.get("translation") is None:
        return None
    if record.get("consistent") is False:
        return None
    w, x, y, z = (float(v) for v in record["quaternion_wxyz"])
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not (norm > 0 and math.isfinite(norm)):
        raise ValueError("record has a zero or non-finite quaternion")
    covariance = record.get("covariance")
    if covariance is None:
        flat = [-1.0] + [0.0] * 35
    else:
        flat = [float(v) for row in covariance for v in row]
        if len(flat) != 36:
            raise ValueError(f"covariance has {len(flat)} values, expected 6x6")
    sec, nanosec = stamp_of(record["capture_time"])
    tx, ty, tz = (float(v) for v in record["translation"])
    return {
        "header": {"frame_id": frame_id, "stamp": {"sec": sec, "nanosec": nanosec}},
        "pose": {
            "position": {"x": tx, "y": ty, "z": tz},
            "orientation": {"x": x / norm, "y": y / norm, "z": z / norm, "w": w / norm},
        },
        "covariance": flat,
    }


def parse_datagram(data: bytes) -> dict:
    return json.loads(data.decode("utf-8"))


def main(args=None) -> None:  # pragma: no cover - needs a ROS 2 install
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from rclpy.node import Node

    class HierlocBridge(Node):
        def __init__(self):
            super().__init__("hierloc_bridge")
            self.socket_path = self.declare_parameter("socket", "/run/hierloc/pose.sock").value
            self.frame_id = self.declare_parameter("frame_id", "map").value
            self.child_frame_id = self.declare_parameter("camera_frame", "camera_optical_frame").value
            publish_tf = self.declare_parameter("publish_tf", False).value
            self.publisher = self.create_publisher(PoseWithCovarianceStamped, "hierloc/pose", 10)
            self.tf = None
            if publish_tf:
                from tf2_ros import TransformBroadcaster

                self.tf = TransformBroadcaster(self)
            if os.path.exists(self.socket_path):
                os.unlink(self.socket_path)  # a socket left by a previous bridge
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self.sock.bind(self.socket_path)
            os.chmod(self.socket_path, 0o660)  # the service (group hierloc-share) may send to it
            self.sock.setblocking(False)
            self.failed = 0
            self.create_timer(0.005, self.poll)
            self.get_logger().info(f"reading {self.socket_path}, publishing hierloc/pose in {self.frame_id}")

        def poll(self):
            while True:
                try:
                    data = self.sock.recv(1 << 20)
                except BlockingIOError:
                    return
                try:
                    fields = record_to_message_fields(parse_datagram(data), self.frame_id)
                except ValueError as error:
                    self.get_logger().warning(f"record ignored: {error}")
                    continue
                if fields is None:
                    self.failed += 1
                    if self.failed % 100 == 1:
                        self.get_logger().info(f"{self.failed} frames without a pose so far")
                    continue
                self.publish(fields)

        def publish(self, fields):
            message = PoseWithCovarianceStamped()
            message.header.frame_id = fields["header"]["frame_id"]
            message.header.stamp.sec = fields["header"]["stamp"]["sec"]
            message.header.stamp.nanosec = fields["header"]["stamp"]["nanosec"]
            position, orientation = fields["pose"]["position"], fields["pose"]["orientation"]
            message.pose.pose.position.x, message.pose.pose.position.y, message.pose.pose.position.z = (
                position["x"],
                position["y"],
                position["z"],
            )
            o = message.pose.pose.orientation
            o.x, o.y, o.z, o.w = orientation["x"], orientation["y"], orientation["z"], orientation["w"]
            message.pose.covariance = fields["covariance"]
            self.publisher.publish(message)
            if self.tf is not None:
                transform = TransformStamped()
                transform.header = message.header
                transform.child_frame_id = self.child_frame_id
                t = transform.transform.translation
                t.x, t.y, t.z = position["x"], position["y"], position["z"]
                transform.transform.rotation = message.pose.pose.orientation
                self.tf.sendTransform(transform)

    rclpy.init(args=args)
    node = HierlocBridge()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.sock.close()
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":  # pragma: no cover
    main()
