"""The live view (``hierloc serve --output foxglove:[HOST:]PORT``): Foxglove's own SDK (the optional
extra ``[live]``, ``foxglove-sdk``) serves the localizer's view over the Foxglove WebSocket protocol,
to Foxglove (app or web: "Open connection", ``ws://HOST:PORT``) or any client of that protocol.

Topics (Foxglove's message schemas, protobuf; frame ``map`` is the map's world, ``camera`` the image):

* ``/hierloc/pose`` (``foxglove.PoseInFrame``): world_from_camera of each localized frame;
* ``/hierloc/trajectory`` (``foxglove.PosesInFrame``): the last ``TRAJECTORY_LENGTH`` poses;
* ``/hierloc/image`` (``foxglove.RawImage``, mono8): the frame as the localizer got it;
* ``/hierloc/keypoints`` (``foxglove.ImageAnnotations``): the pose's inlier keypoints on that image;
* ``/hierloc/place_points`` (``foxglove.PointCloud``, x y z float32): the points of the place that
  gave the pose (its keyframes' points); ``/hierloc/matched_points``: the inliers' map points;
* ``/hierloc/record`` (JSON): the schema-1 record itself, every frame, localized or not.

Off the frame's path: :meth:`LiveView.offer` returns at once when no viewer is subscribed (the
server's listener counts subscriptions), and otherwise only puts the frame's references into a
queue of one; a worker thread builds and logs the messages. When the worker is still busy with
an older frame, that one is replaced (counted in ``dropped``); the SDK's server keeps a bounded
backlog per client and drops a slow client's oldest messages, so a viewer that stops reading never
blocks the service.
"""

from __future__ import annotations

import json
import queue
import threading
from collections import deque

import numpy as np

from ..log import get_logger

log = get_logger("live")

INSTALL_HINT = 'the foxglove output needs the [live] extra: pip install "hierloc[live]" (foxglove-sdk)'
TRAJECTORY_LENGTH = 500
TOPICS = (
    "/hierloc/pose",
    "/hierloc/trajectory",
    "/hierloc/image",
    "/hierloc/keypoints",
    "/hierloc/place_points",
    "/hierloc/matched_points",
    "/hierloc/record",
)


def foxglove_problem() -> str:
    """Why the live view cannot run here ("" when it can)."""
    import importlib.util

    return "" if importlib.util.find_spec("foxglove") is not None else INSTALL_HINT


class _Subscriptions:
    """The server's listener: which (client, channel) pairs are subscribed now."""

    def __init__(self):
        self.pairs: set[tuple[int, int]] = set()
        self.lock = threading.Lock()

    def on_subscribe(self, client, channel) -> None:
        with self.lock:
            self.pairs.add((client.id, channel.id))

    def on_unsubscribe(self, client, channel) -> None:
        with self.lock:
            self.pairs.discard((client.id, channel.id))


def _timestamp(fm, seconds: float):
    return fm.Timestamp.from_epoch_secs(float(seconds))


def _pose(fm, world_from_camera: np.ndarray, quaternion_wxyz) -> object:
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    t = world_from_camera[:3, 3]
    return fm.Pose(position=fm.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])), orientation=fm.Quaternion(x=x, y=y, z=z, w=w))


def _cloud(fm, stamp, xyz: np.ndarray) -> object:
    """float32 points relative to the cloud's pose (a rounded origin when far from 0: UTM keeps its
    centimetres), in frame ``map``."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    middle = xyz.mean(axis=0) if len(xyz) else np.zeros(3)
    origin = np.where(np.abs(middle) > 1e3, np.round(middle), 0.0)
    data = np.ascontiguousarray(xyz - origin, dtype=np.float32)
    fields = [fm.PackedElementField(name=n, offset=4 * i, type=fm.PackedElementFieldNumericType.Float32) for i, n in enumerate("xyz")]
    pose = fm.Pose(position=fm.Vector3(x=float(origin[0]), y=float(origin[1]), z=float(origin[2])), orientation=fm.Quaternion(w=1.0))
    return fm.PointCloud(timestamp=stamp, frame_id="map", pose=pose, point_stride=12, fields=fields, data=data.tobytes())


class LiveView:
    """The Foxglove server and its worker; :meth:`offer` is the only call on the frame's path."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765):
        self.host, self.port = host, port
        self.published = 0  # frames whose messages went to the server
        self.dropped = 0  # frames replaced in the queue by a newer one (the worker was busy)
        self.failed = 0  # frames whose messages could not be built (logged)
        self._queue: queue.Queue = queue.Queue(maxsize=1)
        self._trajectory: deque = deque(maxlen=TRAJECTORY_LENGTH)
        self._subscriptions = _Subscriptions()
        self._server = None
        self._thread = None
        self._stop = threading.Event()

    @property
    def viewers(self) -> int:
        """Subscriptions now (a client subscribed to three topics counts three)."""
        return len(self._subscriptions.pairs)

    def start(self) -> None:
        import foxglove
        import foxglove.channels as fc

        context = self._context = foxglove.Context()  # its own (kept: the server holds it weakly)
        self._server = foxglove.start_server(
            name="hierloc", host=self.host, port=self.port, server_listener=self._subscriptions, context=context
        )
        self.port = self._server.port  # the one bound (0: any free port)
        self._channels = {
            "/hierloc/pose": fc.PoseInFrameChannel("/hierloc/pose", context=context),
            "/hierloc/trajectory": fc.PosesInFrameChannel("/hierloc/trajectory", context=context),
            "/hierloc/image": fc.RawImageChannel("/hierloc/image", context=context),
            "/hierloc/keypoints": fc.ImageAnnotationsChannel("/hierloc/keypoints", context=context),
            "/hierloc/place_points": fc.PointCloudChannel("/hierloc/place_points", context=context),
            "/hierloc/matched_points": fc.PointCloudChannel("/hierloc/matched_points", context=context),
            "/hierloc/record": foxglove.Channel("/hierloc/record", message_encoding="json", context=context),
        }
        self._thread = threading.Thread(target=self._run, name="hierloc-live", daemon=True)
        self._thread.start()
        log.info(f"live view: ws://{self.host}:{self.port} (Foxglove: Open connection), topics {', '.join(TOPICS)}")

    def offer(self, image, result, record: dict, map=None) -> bool:
        """Hand a frame to the worker; False when nobody watches (nothing done). Never blocks."""
        if not self._subscriptions.pairs or self._thread is None:
            return False
        item = (image, result, record, map)
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            try:
                self._queue.get_nowait()  # the older frame goes: the viewer sees the newest
                self.dropped += 1
            except queue.Empty:
                pass
            try:
                self._queue.put_nowait(item)
            except queue.Full:  # the worker took one and another producer filled it: drop this one
                self.dropped += 1
        return True

    def _run(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                if self._stop.is_set():
                    return  # stopped and drained: the last frame offered is shown too
                continue
            try:
                self.publish(*item)
                self.published += 1
            except Exception as error:  # a frame the view cannot show must not end the view
                self.failed += 1
                if self.failed <= 5:
                    log.warning(f"live view: frame {item[2].get('frame')} not shown ({type(error).__name__}: {error})")

    def publish(self, image, result, record: dict, map=None) -> None:
        """Build and log one frame's messages (the worker thread)."""
        import foxglove.messages as fm

        stamp = _timestamp(fm, record.get("capture_time") or record.get("publish_time") or 0.0)
        channels = self._channels
        channels["/hierloc/record"].log(json.dumps(record, separators=(",", ":")).encode())
        if image is not None:
            gray = np.ascontiguousarray(image if image.ndim == 2 else image[..., 0], dtype=np.uint8)
            h, w = gray.shape
            channels["/hierloc/image"].log(
                fm.RawImage(timestamp=stamp, frame_id="camera", width=w, height=h, encoding="mono8", step=w, data=gray.tobytes())
            )
        if not record.get("success"):
            return
        world_from_camera = np.asarray(record["world_from_camera"], dtype=np.float64)
        pose = _pose(fm, world_from_camera, record["quaternion_wxyz"])
        self._trajectory.append(pose)
        channels["/hierloc/pose"].log(fm.PoseInFrame(timestamp=stamp, frame_id="map", pose=pose))
        channels["/hierloc/trajectory"].log(fm.PosesInFrame(timestamp=stamp, frame_id="map", poses=list(self._trajectory)))
        if result is None:
            return
        self._publish_matches(fm, stamp, image, result, map)

    def _publish_matches(self, fm, stamp, image, result, map) -> None:
        points_2d = getattr(result, "inlier_points_2d", None)
        camera = getattr(result, "working_camera", None)
        if points_2d is not None and camera is not None and image is not None and len(points_2d):
            # working-image pixels -> the frame's (both with the top-left pixel's centre at 0.5)
            scale = np.array([image.shape[1] / camera.width, image.shape[0] / camera.height])
            xy = np.asarray(points_2d, dtype=np.float64) * scale
            keypoints = fm.PointsAnnotation(
                timestamp=stamp,
                type=fm.PointsAnnotationType.Points,
                points=[fm.Point2(x=float(u), y=float(v)) for u, v in xy],
                outline_color=fm.Color(r=0.1, g=0.9, b=0.2, a=1.0),
                thickness=4.0,
            )
            self._channels["/hierloc/keypoints"].log(fm.ImageAnnotations(timestamp=stamp, points=[keypoints]))
        points_3d = getattr(result, "inlier_points_3d", None)
        if points_3d is not None and len(points_3d):
            self._channels["/hierloc/matched_points"].log(_cloud(fm, stamp, np.asarray(points_3d)))
        frames = getattr(result, "place_frames", None)
        if map is not None and frames is not None and len(frames):
            ids = np.unique(np.concatenate([map.keyframe_points(int(k)) for k in frames]))
            self._channels["/hierloc/place_points"].log(_cloud(fm, stamp, np.asarray(map.arrays["points_xyz"])[ids]))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._server is not None:
            # The SDK's stop waits for every client's backlog to drain: a viewer that stopped
            # reading would hold the service's shutdown for its keepalive timeout (~50 s measured).
            stopper = threading.Thread(target=self._server.stop, name="hierloc-live-stop", daemon=True)
            stopper.start()
            stopper.join(timeout=1.0)
            if stopper.is_alive():
                log.warning("live view: a viewer is not reading; closing without waiting for it")
            self._server = None
