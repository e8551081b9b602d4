"""``hierloc serve`` as systemd runs it: a subprocess with a test $NOTIFY_SOCKET, real frames
(templering) played as a camera at a set rate, poses read from a unix datagram socket."""

import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from hierloc.cli.main import main as hierloc_main
from hierloc.formats.queries import load_dataset_queries

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def scene(dataset, templering_map):
    """templering's map (no retrieval: serve runs with --prior all) and its query frames."""
    root = dataset("templering")
    work = templering_map.parent  # work / "map": shared with the session, copied where a test replaces it
    queries = load_dataset_queries(root)
    return root, work, queries[0][1], [root / "images" / name for name, _ in queries]


def _gt_centres(root):
    from hierloc.formats.queries import load_queries_gt

    return {name: world_from_camera[:3, 3] for name, world_from_camera in load_queries_gt(root).items()}


def _sequence(folder, frames):
    """frames: paths (linked) or bytes (written) -> folder/000000.png, ..."""
    folder.mkdir()
    for i, frame in enumerate(frames):
        target = folder / f"{i:06d}.png"
        if isinstance(frame, bytes):
            target.write_bytes(frame)
        else:
            os.symlink(frame, target)
    return folder


class Served:
    """One ``hierloc serve`` subprocess and what it says: sd_notify messages and pose records."""

    def __init__(self, tmp, map_dir, camera, source, *extra):
        self.notify_path, self.pose_path = str(tmp / "notify"), str(tmp / "pose.sock")
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(self.notify_path)
        self.poses = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.poses.bind(self.pose_path)
        self.events = []  # (monotonic time, "notify" | "record", payload)
        self.lock = threading.Lock()
        env = dict(os.environ, NOTIFY_SOCKET=self.notify_path, PYTHONUNBUFFERED="1")
        command = [
            sys.executable,
            "-m",
            "hierloc.cli.main",
            "serve",
            "--map",
            str(map_dir),
            "--prior",
            "all",
            "--camera",
            camera.to_string(),
            "--source",
            str(source),
            "--output",
            f"unix:{self.pose_path}",
            *extra,
        ]
        self.stderr_path = tmp / "stderr.txt"
        self.process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=open(self.stderr_path, "w"))
        self._stop = False
        self.thread = threading.Thread(target=self._listen, daemon=True)
        self.thread.start()

    def _listen(self):
        while not self._stop:
            ready, _, _ = select.select([self.notify, self.poses], [], [], 0.05)
            for sock in ready:
                data = sock.recv(1 << 20)
                kind = "notify" if sock is self.notify else "record"
                with self.lock:
                    self.events.append((time.monotonic(), kind, data.decode() if kind == "notify" else json.loads(data)))

    def records(self):
        with self.lock:
            return [payload for _, kind, payload in self.events if kind == "record"]

    def messages(self):
        with self.lock:
            return [payload for _, kind, payload in self.events if kind == "notify"]

    def wait_for(self, condition, timeout=60.0, what="condition"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            if self.process.poll() is not None and not condition():
                time.sleep(0.2)  # let the listener read what was sent before the exit
                if condition():
                    return
                raise AssertionError(f"serve exited ({self.process.returncode}) before {what}: {self.stderr()}")
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}; stderr: {self.stderr()}")

    def stderr(self):
        return self.stderr_path.read_text()

    def close(self):
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self._stop = True
        self.thread.join()
        self.notify.close()
        self.poses.close()


def test_serve_localizes_a_sequence_and_skips_bad_frames(scene, tmp_path):
    root, work, camera, frames = scene
    wrong_size = cv2.imencode(".png", np.full((300, 300), 128, np.uint8))[1].tobytes()
    corrupt = frames[1].read_bytes()[:2000]  # a truncated PNG
    sequence = [frames[0], frames[1], corrupt, frames[2], wrong_size, frames[3]]
    served = Served(tmp_path, work / "map", camera, _sequence(tmp_path / "seq", sequence), "--rate", "0")
    try:
        assert served.process.wait(timeout=120) == 0  # a finite source ends the service, exit 0
        time.sleep(0.2)
    finally:
        served.close()
    messages, records = served.messages(), served.records()
    kinds = [(kind, payload if kind == "notify" else payload["frame"]) for _, kind, payload in served.events]
    ready = kinds.index(("notify", "READY=1"))
    assert all(kind == "notify" for kind, _ in kinds[:ready])  # READY before any record
    assert messages[-1] == "STOPPING=1" and any(m.startswith("STATUS=") for m in messages)
    assert "WATCHDOG=1" in messages
    assert [r["frame"] for r in records] == list(range(6)) and all(r["dropped"] == 0 for r in records)
    assert [r["success"] for r in records] == [True, True, False, True, False, True], [r["reason"] for r in records]
    assert "bad frame" in records[2]["reason"] and "cannot read image" in records[2]["reason"]
    assert "300x300" in records[4]["reason"] and "intrinsics are for 640x480" in records[4]["reason"]
    centres = _gt_centres(root)
    for record, path in zip([records[i] for i in (0, 1, 3, 5)], [frames[i] for i in range(4)]):
        assert record["schema"] == 1 and record["name"].endswith(".png")
        assert np.linalg.norm(np.array(record["translation"]) - centres[path.name]) < 0.01  # templering: ~0.1 m object
        assert record["publish_time"] >= record["capture_time"]
        covariance = np.array(record["covariance"])
        assert covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(covariance) > 0)
        assert np.sqrt(covariance[0, 0]) < 0.01  # a position standard deviation below 1 cm
        assert record["prior"] == "all" and record["inliers"] >= 12
        assert set(record["timings_ms"]) >= {"features", "matching", "pnp", "total"}
    assert "bad frame" in served.stderr()


def test_serve_drops_frames_when_the_rate_exceeds_processing(scene, tmp_path):
    _, work, camera, frames = scene
    served = Served(tmp_path, work / "map", camera, _sequence(tmp_path / "seq", frames[:12]), "--rate", "40")
    try:
        assert served.process.wait(timeout=120) == 0
        time.sleep(0.2)
    finally:
        served.close()
    records = served.records()
    dropped = sum(r["dropped"] for r in records)
    assert dropped > 0  # 40 Hz is far beyond a frame every ~100+ ms
    assert len(records) + dropped == 12 and records[-1]["frame"] == 11  # the newest frame is never dropped
    indices = [r["frame"] for r in records]
    assert all(b - a - 1 == r["dropped"] for a, b, r in zip(indices, indices[1:], records[1:]))
    assert all(r["success"] for r in records)
    status = [m for m in served.messages() if m.startswith("STATUS=")]
    assert f"{len(records)} frames" in status[-1] and f"{dropped} dropped" in status[-1]


def test_serve_reloads_on_sighup_and_stops_on_sigterm(scene, tmp_path):
    _, work, camera, frames = scene
    profile = tmp_path / "robot.yaml"
    light = "features:\n  max_keypoints: 600\n  resize_max: 400\n"  # short frames: the one in flight ends soon
    profile.write_text(f"base: default\nname: first\n{light}")
    shutil.copytree(work / "map", tmp_path / "map")  # this test replaces it
    served = Served(
        tmp_path, tmp_path / "map", camera, _sequence(tmp_path / "seq", frames[:3]), "--rate", "4", "--loop", "--profile", str(profile)
    )
    try:
        served.wait_for(lambda: any(r["profile"] == "first" for r in served.records()), what="a record")
        profile.write_text(f"base: default\nname: second\n{light}matching:\n  epsilon: 9.0\n")
        served.process.send_signal(signal.SIGHUP)
        served.wait_for(lambda: any(r["profile"] == "second" for r in served.records()), what="the reload")
        assert [r["setting"]["epsilon"] for r in served.records() if r["profile"] == "second"][0] == 9.0
        profile.write_text("base: default\nname: broken\nmatching:\n  epsilon: -1\n")
        served.process.send_signal(signal.SIGHUP)
        served.wait_for(lambda: "reload refused" in served.stderr(), what="the refusal")
        assert "epsilon" in served.stderr().split("reload refused", 1)[1]
        count = len(served.records())
        served.wait_for(lambda: len(served.records()) >= count + 2, what="records after the refusal")
        assert all(r["profile"] == "second" for r in served.records()[count:])  # the old one kept
        # A good profile again and the map directory replaced (as an operator swaps in a new map).
        profile.write_text(f"base: default\nname: third\n{light}")
        shutil.copytree(work / "map", tmp_path / "map.next")
        os.rename(tmp_path / "map", tmp_path / "map.previous")
        os.rename(tmp_path / "map.next", tmp_path / "map")
        served.process.send_signal(signal.SIGHUP)
        served.wait_for(lambda: any(r["profile"] == "third" for r in served.records()), what="the map reload")
        assert "changed: loading it again" in served.stderr()
        assert served.process.poll() is None
        sent = time.monotonic()
        served.process.send_signal(signal.SIGTERM)
        assert served.process.wait(timeout=10) == 0
        assert time.monotonic() - sent < 2.0
        time.sleep(0.2)
    finally:
        served.close()
    assert served.messages()[-1] == "STOPPING=1" and "RELOADING=1" in served.messages()
    frames_seen = [r["frame"] for r in served.records()]
    assert frames_seen == sorted(frames_seen) and len(set(frames_seen)) == len(frames_seen)


def test_serve_refuses_bad_arguments(scene, tmp_path, capsys):
    _, work, camera, frames = scene
    base = ["serve", "--map", str(work / "map"), "--prior", "all", "--camera", camera.to_string()]
    for extra, message in [
        (["--source", str(tmp_path / "none"), "--output", "stdout"], "no such source"),
        (["--source", str(frames[0].parent), "--output", "stdout", "--prior", "retrieval"], "cannot run on this map"),
        (["--source", str(frames[0].parent), "--output", "stdout", "--calibration", str(tmp_path / "c.yaml")], "--camera"),
        (["--source", str(frames[0].parent), "--output", "udp:192.0.2.1:5005"], "--allow-remote"),
        (["--source", str(frames[0].parent)], "no output"),
        (["--output", "stdout"], "--source SOURCE or --watch DIR"),
    ]:
        assert hierloc_main(base + extra) == 2
        assert message in capsys.readouterr().err


def test_serve_reads_odometry_while_serving(scene, tmp_path):
    """``serve --odometry``: the socket stays bound while the loop runs (a merge had closed it before
    the loop: every datagram lost, issue 27), the stream predicts from it, and it goes with the service."""
    from hierloc.cli.main import build_parser
    from hierloc.serve.service import _start_service

    root, work, camera, frames = scene
    socket_path, out = tmp_path / "odom.sock", tmp_path / "poses.jsonl"
    # every pose agrees with the motion model, whatever the machine's timing (the frames' stamps are
    # their capture times): the prediction after the first pose then comes from the odometry
    profile = tmp_path / "lenient.yaml"
    profile.write_text(
        "base: default\nname: lenient\nstream:\n  confirm: 1\n  max_deviation_m: 100.0\n  max_acceleration: 1000.0\n"
        "  max_speed: 1000.0\n  max_angular_speed: 100000.0\n"
    )
    argv = ["serve", "--map", str(work / "map"), "--prior", "all", "--camera", camera.to_string(), "--rate", "0", "--stream"]
    argv += ["--profile", str(profile)]
    argv += ["--source", str(_sequence(tmp_path / "seq", frames[:8])), "--out", str(out), "--odometry", f"unix:{socket_path}"]
    service = _start_service(build_parser().parse_args(argv))
    sender = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    done = threading.Event()

    def send():  # the robot's odometry: standing still, 100 Hz, stamped on the frames' clock
        ahead = -10.0  # the first measurement starts the chain before any frame; later ones cover each
        while not done.is_set():  # frame's stamp even when a loaded machine delays this thread
            message = {"schema": "hierloc-odometry", "version": 1, "stamp": time.time() + ahead, "translation": [0.0, 0.0, 0.0]}
            ahead = 1.0
            message["quaternion_wxyz"] = [1.0, 0.0, 0.0, 0.0]
            try:
                sender.sendto(json.dumps(message).encode(), str(socket_path))
            except OSError:
                pass  # the service has gone (after its loop)
            time.sleep(0.01)

    thread = threading.Thread(target=send, daemon=True)
    try:
        odometry = service.inputs[0]
        thread.start()
        deadline = time.monotonic() + 10
        while odometry.received < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert odometry.received >= 3 and socket_path.exists()  # bound and read after start-up
        assert service.run(max_frames=8) == 0
    finally:
        done.set()
        thread.join()
        sender.close()
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 8 and all(r["tracking_state"] is not None for r in records)
    assert "odometry" in [r["predicted_from"] for r in records]  # a prediction came from the datagrams
    assert not socket_path.exists() and service.inputs == []  # closed and unlinked with the service
