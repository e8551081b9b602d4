"""The live view (issue 30): ``serve --output foxglove:PORT``, seen by a client of the documented
Foxglove WebSocket protocol (https://github.com/foxglove/ws-protocol: subprotocol
``foxglove.websocket.v1``, which foxglove-sdk 0.30 calls ``foxglove.sdk.v1``; ``advertise`` lists
channels with their schema; ``subscribe``; binary ``0x01`` message data: subscription id u32, log
time u64, payload)."""

from __future__ import annotations

import base64
import json
import os
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
websockets_exceptions = pytest.importorskip("websockets.exceptions")

from helpers import write_png  # noqa: E402

from hierloc.config import load_profile  # noqa: E402
from hierloc.localize.localizer import Localizer  # noqa: E402
from hierloc.serve.service import Service  # noqa: E402
from hierloc.serve.sources import ImageSequenceSource  # noqa: E402
from hierloc.serve.systemd import Notifier  # noqa: E402
from hierloc.stream.live import TOPICS  # noqa: E402
from hierloc.stream.outputs import FoxgloveOutput, JsonlOutput, OutputError, open_output  # noqa: E402


class FoxgloveClient:
    """A Foxglove WebSocket client: subscribes to every advertised topic, decodes protobuf with
    the schema the server sent (a FileDescriptorSet) and JSON as JSON."""

    def __init__(self, port: int):
        connection = websockets_sync.connect(
            f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=10, max_size=None
        )
        self.ws = connection.__enter__()  # websockets 17 wants the context-manager form
        self.channels = {}  # subscription id -> (topic, decode)
        deadline = time.monotonic() + 10
        while len(self.channels) < 7 and time.monotonic() < deadline:
            message = json.loads(self.ws.recv(timeout=10))
            if message.get("op") == "advertise":
                self._subscribe(message["channels"])

    def _subscribe(self, channels):
        subscriptions = []
        for channel in channels:
            sub = len(self.channels) + 1
            self.channels[sub] = (channel["topic"], self._decoder(channel))
            subscriptions.append({"id": sub, "channelId": channel["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    @staticmethod
    def _decoder(channel):
        if channel["encoding"] == "json":
            return json.loads
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
        pool = descriptor_pool.DescriptorPool()
        for file in files.file:
            pool.Add(file)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
        return cls.FromString

    def messages(self, quiet_s: float = 2.0, timeout_s: float = 30.0) -> dict:
        """{topic: [decoded, ...]} of what arrives until nothing has for ``quiet_s``."""
        got: dict = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = self.ws.recv(timeout=quiet_s)
            except (TimeoutError, websockets_exceptions.ConnectionClosed):  # quiet, or the service ended
                break
            if isinstance(data, bytes) and data[0] == 0x01:
                sub, _ = struct.unpack_from("<IQ", data, 1)
                topic, decode = self.channels[sub]
                got.setdefault(topic, []).append(decode(data[13:]))
        return got

    def close(self):
        self.ws.close()


@pytest.fixture(scope="module")
def scene(build_synthetic_map, tmp_path_factory):
    map, queries = build_synthetic_map()
    folder = tmp_path_factory.mktemp("frames")
    paths = []
    for i, (image, _, _) in enumerate(queries):
        write_png(folder / f"q{i}.png", image)
        paths.append(folder / f"q{i}.png")
    localizer = Localizer(map, load_profile("default").replace(localizer={"prior": "all"}))
    return localizer, queries[0][1], paths


def _wait(condition, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)
    return condition()


def test_a_client_receives_the_pose_of_the_record(scene, tmp_path):
    localizer, camera, paths = scene
    live = open_output("foxglove:0")
    jsonl = JsonlOutput(tmp_path / "poses.jsonl")
    service = Service(localizer, camera, ImageSequenceSource(paths, 0.0), [jsonl, live], notify=Notifier(""))
    client = FoxgloveClient(live.view.port)
    try:
        assert {t for t, _ in client.channels.values()} == set(TOPICS)
        assert _wait(lambda: live.view.viewers == 7)
        got = {}
        reader = threading.Thread(target=lambda: got.update(client.messages()), daemon=True)
        reader.start()  # reads while the service runs (it closes the server when it ends)
        service.run(max_frames=len(paths))
        reader.join(timeout=60)
        records = [json.loads(line) for line in (tmp_path / "poses.jsonl").read_text().splitlines()]
        assert any(r["success"] for r in records), "the synthetic queries localize"
    finally:
        client.close()
        service.close()
    shown = got["/hierloc/record"]
    assert len(shown) == live.view.published >= 1
    for message in shown:  # the records themselves, as jsonl got them
        assert message == next(r for r in records if r["frame"] == message["frame"])
    # Per frame the worker logs the record, the image, then (localized) the pose, the trajectory,
    # the keypoints, the matched and the place's points: the last localized record is the last pose's.
    record = [r for r in shown if r["success"]][-1]
    pose = got["/hierloc/pose"][-1]
    assert pose.frame_id == "map" and len(got["/hierloc/pose"]) == sum(r["success"] for r in shown)
    assert [pose.pose.position.x, pose.pose.position.y, pose.pose.position.z] == record["translation"]
    w, x, y, z = record["quaternion_wxyz"]
    assert [pose.pose.orientation.w, pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z] == [w, x, y, z]
    assert len(got["/hierloc/keypoints"][-1].points[0].points) == record["inliers"]
    assert len(got["/hierloc/matched_points"][-1].data) == 12 * record["inliers"]
    assert len(got["/hierloc/place_points"][-1].data) >= 12 * record["inliers"]
    assert len(got["/hierloc/trajectory"][-1].poses) == len(got["/hierloc/pose"])
    image = got["/hierloc/image"][-1]
    keep = os.environ.get("HIERLOC_SCREENSHOTS")  # the README's picture of what a viewer receives
    if keep:
        import cv2

        frame = got["/hierloc/image"][shown.index(record)]  # one image per frame, in record order: the pose's frame
        drawn = cv2.cvtColor(np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width), cv2.COLOR_GRAY2BGR)
        for point in got["/hierloc/keypoints"][-1].points[0].points:
            cv2.circle(drawn, (int(point.x), int(point.y)), 3, (40, 220, 40), -1)
        text = f"/hierloc/image + /hierloc/keypoints: {record['inliers']} inliers, frame {record['frame']}"
        cv2.putText(drawn, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1)
        Path(keep).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(Path(keep) / "live_view.png"), drawn)
    assert (image.width, image.height, image.encoding) == (camera.width, camera.height, "mono8") and len(
        image.data
    ) == camera.width * camera.height


def test_without_a_viewer_nothing_is_done(scene):
    localizer, camera, paths = scene
    live = open_output("foxglove:0")
    live.open()
    try:
        image = np.zeros((camera.height, camera.width), np.uint8)
        live.observe(image, None, {"frame": 0, "success": False}, localizer)
        assert live.sent == 0 and live.lost == 0 and live.view.published == 0
    finally:
        live.close()


class _QuickLocalizer:
    """Localizes every frame at once at the origin: the test is about the view, not the localizer."""

    def __init__(self):
        self.profile = load_profile("default")

    def localize(self, image, camera):
        from hierloc.localize.localizer import Result

        return Result(True, np.eye(4), np.eye(4), 0, 0, 1, 1, np.zeros(0, np.int32), {"total": 0.1}, 1, 0.0, path="places")


@pytest.mark.slow
def test_a_viewer_that_stops_reading_does_not_stop_the_service(tmp_path):
    """A client subscribes to everything and never reads again while ~65 MB of frames are
    published: the server's backlog and the view's queue of one drop them; the service writes
    every record and ends, and a second viewer is served all the while."""
    import cv2

    from hierloc.geometry import Camera

    big = tmp_path / "big.png"
    cv2.imwrite(str(big), np.random.default_rng(0).integers(0, 255, (900, 1200), dtype=np.uint8))
    camera = Camera("PINHOLE", 1200, 900, (1000.0, 1000.0, 600.0, 450.0))
    live = open_output("foxglove:0")
    jsonl = JsonlOutput(tmp_path / "poses.jsonl")
    frames = 60
    service = Service(_QuickLocalizer(), camera, ImageSequenceSource([big], 0.0, loop=True), [jsonl, live], notify=Notifier(""))
    stalled = FoxgloveClient(live.view.port)  # subscribed; from here on it reads nothing
    reading = FoxgloveClient(live.view.port)
    try:
        assert _wait(lambda: live.view.viewers == 14)
        got = {}
        reader = threading.Thread(target=lambda: got.update(reading.messages()), daemon=True)
        reader.start()
        runner = threading.Thread(target=service.run, kwargs={"max_frames": frames}, daemon=True)
        runner.start()
        runner.join(timeout=30)  # with the SDK's own stop the service's end waited ~50 s for the stalled viewer
        assert not runner.is_alive(), "the service stalled behind a viewer that stopped reading"
        reader.join(timeout=30)
        assert len((tmp_path / "poses.jsonl").read_text().splitlines()) == frames
        assert live.sent == frames and not live.broken
        assert live.view.published + live.view.dropped == frames  # each frame shown or replaced by a newer one
        assert len(got.get("/hierloc/record", [])) >= 1 and got["/hierloc/record"][-1]["frame"] == frames - 1  # the reader saw the end
    finally:
        stalled.close()
        reading.close()
        service.close()


def test_remote_addresses_and_bad_ports_are_refused():
    with pytest.raises(OutputError, match="not a loopback address.*--allow-remote"):
        open_output("foxglove:8.8.8.8:8765")
    assert isinstance(open_output("foxglove:8.8.8.8:8765", allow_remote=True), FoxgloveOutput)  # not opened: nothing bound
    for spec in ("foxglove:", "foxglove:abc", "foxglove:70000", "foxglove:localhost:-1"):
        with pytest.raises(OutputError, match="foxglove"):
            open_output(spec)


def test_without_the_sdk_the_error_names_the_extra(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "foxglove" else real(name, *a))
    with pytest.raises(OutputError, match=r'pip install "hierloc\[live\]"'):
        open_output("foxglove:8765")
