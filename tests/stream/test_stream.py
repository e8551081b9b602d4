"""The robot side, piece by piece: sources and the one-slot buffer, intrinsics, bad-frame checks,
outputs, the pose record and its covariance, sd_notify, and the ROS 2 conversion (no ROS)."""

import importlib.util
import json
import socket
import threading
import time

import cv2
import numpy as np
import pytest
from helpers import REPO

from hierloc.formats.poses import KEYS, encode, make_record
from hierloc.geometry import Camera, pose_matrix, qvec_to_rotmat
from hierloc.localize.covariance import pose_covariance, reprojection_jacobian
from hierloc.serve.sources import (
    CameraSource,
    Frame,
    ImageSequenceSource,
    LatestFrame,
    SourceError,
    camera_from_args,
    frame_problem,
    has_backend,
    load_calibration,
    open_source,
)
from hierloc.serve.systemd import Notifier, StartupExtender
from hierloc.stream.outputs import JsonlOutput, OutputError, UdpOutput, UnixOutput, open_output, repair_torn_tail


def _images(folder, count, size=(24, 32)):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        path = folder / f"{i:06d}.png"
        cv2.imwrite(str(path), np.full(size, i * 10 % 250, np.uint8))
        paths.append(path)
    return paths


# --- the slot ------------------------------------------------------------------------------------
def test_slot_keeps_the_newest_and_counts_the_dropped():
    slot = LatestFrame()
    assert slot.take(0.0) == (None, 0)
    for i in range(3):
        slot.put(Frame(i, str(i), float(i), None))
    frame, dropped = slot.take(0.0)
    assert frame.index == 2 and dropped == 2 and slot.dropped_total == 2
    assert slot.take(0.0) == (None, 0)  # nothing left: one slot, not a queue
    slot.put(Frame(3, "3", 3.0, None))
    slot.close()
    assert not slot.closed  # a frame is still there to take
    frame, dropped = slot.take(1.0)
    assert frame.index == 3 and dropped == 0 and slot.closed
    started = time.monotonic()
    assert slot.take(5.0) == (None, 0) and time.monotonic() - started < 1.0  # closed: no wait


def test_played_sequence_drops_when_the_consumer_is_slow(tmp_path):
    paths = _images(tmp_path / "seq", 30)
    source = ImageSequenceSource(paths, rate=200.0).start()
    taken, dropped = [], 0
    while not source.ended:
        frame, d = source.next_frame(0.5)
        if frame is not None:
            taken.append(frame)
            dropped += d
            time.sleep(0.03)  # 6x slower than the frames come
    assert len(taken) + dropped == 30 == source.delivered
    assert dropped > 0 and dropped == source.dropped_total
    assert taken[-1].name == "000029.png"  # the last frame is never dropped: it is the newest
    assert [f.index for f in taken] == sorted(f.index for f in taken)
    assert all(f.image.shape == (24, 32) for f in taken)


def test_lockstep_rate_zero_delivers_every_frame_in_order(tmp_path):
    _images(tmp_path / "seq", 5)
    source = open_source(str(tmp_path / "seq" / "%06d.png"), rate=0)
    source.start()
    names = []
    while not source.ended:
        frame, dropped = source.next_frame(0.5)
        if frame is not None:
            assert dropped == 0
            names.append(frame.name)
            time.sleep(0.01)
    assert names == [f"{i:06d}.png" for i in range(5)]


def test_loop_replays_and_a_corrupt_file_is_a_frame_with_an_error(tmp_path):
    paths = _images(tmp_path / "seq", 2)
    paths[1].write_bytes(b"\x89PNG truncated")
    source = ImageSequenceSource(paths, rate=0, loop=True).start()
    frames = []
    while len(frames) < 5:
        frame, _ = source.next_frame(1.0)
        assert frame is not None
        frames.append(frame)
    source.stop()
    assert [f.name for f in frames] == ["000000.png", "000001.png"] * 2 + ["000000.png"]
    assert [f.index for f in frames] == list(range(5))
    assert frames[1].image is None and "cannot read image" in frames[1].error and str(paths[1]) in frames[1].error


def test_source_specs(tmp_path):
    _images(tmp_path / "seq", 3)
    (tmp_path / "seq" / "notes.txt").write_text("not a frame")
    folder = open_source(str(tmp_path / "seq"))
    assert [p.name for p in folder.paths] == ["000000.png", "000001.png", "000002.png"] and folder.rate == 10.0
    assert open_source(str(tmp_path / "seq" / "%d.png"), rate=5).rate == 5.0
    assert open_source(f"watch:{tmp_path / 'drop'}").watch == tmp_path / "drop"
    assert isinstance(open_source("v4l2:0"), CameraSource) and isinstance(open_source("/dev/video0"), CameraSource)
    if has_backend(cv2.CAP_GSTREAMER):
        assert isinstance(open_source("gst:videotestsrc ! appsink"), CameraSource)
    else:  # the pip wheels: refused up front with the reason, not a camera that never opens
        with pytest.raises(SourceError, match="without GStreamer"):
            open_source("gst:videotestsrc ! appsink")
    for spec, message in [
        (str(tmp_path / "seq" / "%06d.jpg"), "no file matches"),
        (str(tmp_path / "seq" / "%d-%d.png"), "one %d"),
        (str(tmp_path / "nowhere"), "no such source"),
        (str(tmp_path / "seq" / "notes.txt"), "not a video"),
        (str(tmp_path / "empty"), "no such source"),
        ("v4l2:cam", "device number"),
    ]:
        with pytest.raises(SourceError, match=message):
            open_source(spec)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no images"):
        open_source(str(tmp_path / "empty"))
    with pytest.raises(SourceError, match="rate"):
        open_source(str(tmp_path / "seq"), rate=-1)


def test_video_file_is_played(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    if not writer.isOpened():
        pytest.skip("this OpenCV build writes no MJPG AVI")
    for i in range(4):
        writer.write(np.full((24, 32, 3), 60 * i, np.uint8))
    writer.release()
    source = open_source(str(path), rate=0)
    assert source.rate == 0
    source.start()
    frames = []
    while not source.ended:
        frame, _ = source.next_frame(1.0)
        if frame is not None:
            frames.append(frame)
    assert [f.name for f in frames] == [f"clip.avi:{i}" for i in range(4)]
    assert frames[0].image.shape == (24, 32, 3)
    assert open_source(str(path)).rate == pytest.approx(25.0)  # default: the video's own rate


class _FlakyCapture:
    """A camera that fails to open twice, delivers 3 frames, loses the device, then comes back."""

    opens = 0

    def __init__(self, spec):
        type(self).opens += 1
        self.open = type(self).opens not in (1, 2, 4)
        self.reads = 0

    def isOpened(self):
        return self.open

    def read(self):
        self.reads += 1
        if type(self).opens == 3 and self.reads > 3:
            return False, None
        return True, np.zeros((4, 4, 3), np.uint8)

    def release(self):
        self.open = False


def test_camera_is_reopened_with_backoff():
    source = CameraSource("v4l2:9", open_capture=_FlakyCapture, backoff_s=(0.01, 0.04)).start()
    seen, statuses = 0, set()
    deadline = time.monotonic() + 5
    while seen < 6 and time.monotonic() < deadline:
        statuses.add(source.status.split(",")[0])
        frame, dropped = source.next_frame(0.1)
        seen += (frame is not None) + dropped
    source.stop()
    assert seen >= 6 and _FlakyCapture.opens >= 5 and source.reopens >= 1


# --- intrinsics and frames -------------------------------------------------------------------------
def _write_calibration(path, K, distortion, size=(640, 480)):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", size[0])
    storage.write("image_height", size[1])
    storage.write("camera_matrix", np.asarray(K, dtype=np.float64))
    storage.write("distortion_coefficients", np.asarray(distortion, dtype=np.float64).reshape(1, -1))
    storage.release()


def test_calibration_file(tmp_path):
    K = [[525.0, 0, 319.5], [0, 526.0, 239.5], [0, 0, 1]]
    _write_calibration(tmp_path / "c.yaml", K, [0.1, -0.2, 0.001, 0.002, 0.0])
    camera = load_calibration(tmp_path / "c.yaml")
    assert camera.model == "OPENCV" and (camera.width, camera.height) == (640, 480)
    assert camera.params == (525.0, 526.0, 320.0, 240.0, 0.1, -0.2, 0.001, 0.002)  # principal point +0.5
    _write_calibration(tmp_path / "p.yaml", K, [0, 0, 0, 0, 0])
    assert load_calibration(tmp_path / "p.yaml") == Camera("PINHOLE", 640, 480, (525.0, 526.0, 320.0, 240.0))
    # ROS camera_calibration's layout (plain YAML, rows/cols/data) reads the same.
    (tmp_path / "ros.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: cam\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [525.0, 0, 319.5, 0, 526.0, 239.5, 0, 0, 1]\ndistortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\n"
    )
    assert load_calibration(tmp_path / "ros.yaml").params == (525.0, 526.0, 320.0, 240.0)
    _write_calibration(tmp_path / "k3.yaml", K, [0.1, 0, 0, 0, 0.05])
    _write_calibration(tmp_path / "neg.yaml", [[-525.0, 0, 319.5], [0, 526.0, 239.5], [0, 0, 1]], [0, 0, 0, 0])
    (tmp_path / "nok.yaml").write_text("%YAML:1.0\nimage_width: 640\nimage_height: 480\n")
    (tmp_path / "junk.yaml").write_text("\x00\x01 not yaml [")
    for name, message in [
        ("k3.yaml", "k3"),
        ("neg.yaml", "focal length"),
        ("nok.yaml", "missing camera_matrix"),
        ("junk.yaml", "junk.yaml"),
        ("absent.yaml", "not found"),
    ]:
        with pytest.raises(SourceError, match=message) as error:
            load_calibration(tmp_path / name)
        assert name in str(error.value)


def test_camera_from_args():
    assert camera_from_args("PINHOLE 64 48 50 50 32 24", None).width == 64
    with pytest.raises(SourceError, match="once"):
        camera_from_args(None, None)
    with pytest.raises(SourceError, match="principal point"):
        camera_from_args("PINHOLE 64 48 50 50 320 24", None)
    with pytest.raises(SourceError, match="--camera"):
        camera_from_args("PINHOLE 64 48 50", None)


def test_frame_problems():
    camera = Camera("PINHOLE", 64, 48, (50, 50, 32, 24))
    assert frame_problem(np.zeros((48, 64), np.uint8), camera) == ""
    assert frame_problem(np.zeros((96, 128, 3), np.uint8), camera) == ""  # same aspect: intrinsics scale
    assert "intrinsics are for 64x48" in frame_problem(np.zeros((48, 48), np.uint8), camera)
    assert "depth" in frame_problem(np.zeros((48, 64), np.uint16), camera)
    assert "channels" in frame_problem(np.zeros((48, 64, 2), np.uint8), camera)
    assert "empty" in frame_problem(np.zeros((0, 0), np.uint8), camera)


# --- outputs -------------------------------------------------------------------------------------
def test_unix_and_udp_outputs_deliver_and_never_block(tmp_path):
    path = str(tmp_path / "p.sock")
    output = UnixOutput(path)
    output.send(b"{}\n")  # no reader yet: counted, no exception
    assert output.lost == 1 and output.sent == 0
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as reader:
        reader.bind(path)
        reader.settimeout(2)
        output.send(b'{"a":1}\n')
        assert reader.recv(1 << 16) == b'{"a":1}\n'
        for _ in range(2000):  # nobody reads: the socket buffer fills, sends are dropped, not blocked
            output.send(b"x" * 1000)
        assert output.lost > 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as reader:
        reader.bind(("127.0.0.1", 0))
        reader.settimeout(2)
        udp = open_output(f"udp:localhost:{reader.getsockname()[1]}")
        udp.send(b'{"b":2}\n')
        assert reader.recv(1 << 16) == b'{"b":2}\n'
    with pytest.raises(OutputError, match="--allow-remote"):
        open_output("udp:192.0.2.7:5005")
    assert isinstance(UdpOutput("192.0.2.7", 5005, allow_remote=True), UdpOutput)
    for spec in ["udp:localhost", "udp:localhost:0", "tcp:x", "jsonl:", "nonsense"]:
        with pytest.raises(OutputError):
            open_output(spec)


def test_jsonl_output_repairs_a_torn_tail(tmp_path):
    path = tmp_path / "poses.jsonl"
    path.write_bytes(b'{"frame":0}\n{"frame":1}\n{"fra')
    output = JsonlOutput(path)
    output.open()
    assert output.last_record == {"frame": 1}
    output.send(b'{"frame":2}\n')
    output.close()
    assert [json.loads(line)["frame"] for line in path.read_text().splitlines()] == [0, 1, 2]
    path.write_bytes(b"torn with no line at all")
    assert repair_torn_tail(path) is None and path.read_bytes() == b""
    assert repair_torn_tail(tmp_path / "absent") is None


# --- the record and its covariance ---------------------------------------------------------------
def _scene(num=60, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    R = qvec_to_rotmat([0.9, 0.1, -0.2, 0.05])
    world_from_camera = pose_matrix(R, [0.3, -0.1, 0.5])
    points_camera = np.c_[rng.uniform(-2, 2, (num, 2)), rng.uniform(3, 8, num)]
    points_world = points_camera @ R.T + world_from_camera[:3, 3]
    pixels = points_camera[:, :2] / points_camera[:, 2:] * 500.0 + [320, 240]
    return K, world_from_camera, points_world, pixels


def _perturb(world_from_camera, delta):
    R = cv2.Rodrigues(np.asarray(delta[3:], dtype=np.float64))[0] @ world_from_camera[:3, :3]
    return pose_matrix(R, world_from_camera[:3, 3] + delta[:3])


def _pixels(world_from_camera, K, points):
    camera_from_world = np.linalg.inv(world_from_camera)
    p = points @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    return p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def test_jacobian_matches_finite_differences():
    K, T, points, _ = _scene(10)
    J = reprojection_jacobian(T, K, points)
    assert J.shape == (20, 6)
    step = 1e-6
    numeric = np.stack(
        [
            ((_pixels(_perturb(T, step * e), K, points) - _pixels(_perturb(T, -step * e), K, points)) / (2 * step)).reshape(-1)
            for e in np.eye(6)
        ],
        axis=1,
    )
    assert np.allclose(J, numeric, rtol=1e-5, atol=1e-4)
    assert reprojection_jacobian(T, K, np.zeros((0, 3))).shape == (0, 6)


def test_covariance_predicts_the_spread_of_pnp_estimates():
    """1 px noise: the covariance of the solution on one noisy draw matches the scatter of
    solvePnP over many draws (same points), within Monte-Carlo error."""
    K, T, points, pixels = _scene(80)
    rng = np.random.default_rng(1)
    predicted, estimates = [], []
    for _ in range(300):
        noisy = pixels + rng.normal(0, 1.0, pixels.shape)
        camera_from_world = np.linalg.inv(T)
        rvec = cv2.Rodrigues(camera_from_world[:3, :3])[0]
        _, rvec, tvec = cv2.solvePnP(
            points, noisy - 0.0, K, None, rvec, camera_from_world[:3, 3].copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE
        )
        estimate = np.linalg.inv(pose_matrix(cv2.Rodrigues(rvec)[0], tvec.reshape(3)))
        predicted.append(pose_covariance(estimate, K, noisy, points))
        # The error as the covariance defines it: centre offset, world-axis rotation vector.
        rotation = cv2.Rodrigues(estimate[:3, :3] @ T[:3, :3].T)[0].reshape(3)
        estimates.append(np.r_[estimate[:3, 3] - T[:3, 3], rotation])
    empirical = np.cov(np.array(estimates).T)
    mean_predicted = np.mean(predicted, axis=0)
    ratio = np.diag(mean_predicted) / np.diag(empirical)
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio
    correlation = np.corrcoef(mean_predicted.reshape(-1), empirical.reshape(-1))[0, 1]
    assert correlation > 0.97
    one = predicted[0]
    assert one.shape == (6, 6) and np.allclose(one, one.T) and np.all(np.linalg.eigvalsh(one) > 0)


def test_covariance_scales_with_the_residual_and_refuses_too_few_points():
    K, T, points, pixels = _scene(40)
    rng = np.random.default_rng(2)
    noise = rng.normal(0, 1.0, pixels.shape)
    small = pose_covariance(T, K, pixels + noise, points)
    large = pose_covariance(T, K, pixels + 3 * noise, points)
    assert np.allclose(large, 9 * small)  # same Jacobian, residual variance x 9
    assert np.allclose(pose_covariance(T, K, pixels, points), 0, atol=1e-20)  # exact matches: no doubt
    assert pose_covariance(T, K, pixels[:3], points[:3]) is None
    assert pose_covariance(T, K, np.zeros((0, 2)), np.zeros((0, 3))) is None
    behind = points.copy()
    behind[0] = T[:3, 3] - 2 * T[:3, 2]  # a point behind the camera
    assert pose_covariance(T, K, pixels, behind) is None


def test_record_schema():
    T = pose_matrix(qvec_to_rotmat([0.5, 0.5, -0.5, 0.5]), [1.0, 2.0, 3.0])
    result = {
        "success": True,
        "world_from_camera": T.tolist(),
        "num_inliers": 42,
        "num_prior_frames": 10,
        "epsilon": 3.0,
        "timings_ms": {"total": 120.0},
        "num_matches": 80,
        "reason": "",
    }
    record = make_record(7, "f.png", 100.25, 100.5, 3, result, {"num_prior_frames": 10}, np.eye(6) * 1e-4)
    assert set(KEYS) <= set(record) and record["schema"] == 1 and record["num_matches"] == 80
    assert record["quaternion_wxyz"] == pytest.approx([0.5, 0.5, -0.5, 0.5])
    assert record["translation"] == [1.0, 2.0, 3.0] and record["inliers"] == 42 and record["dropped"] == 3
    assert record["covariance"][0][0] == 1e-4 and record["publish_time"] - record["capture_time"] == 0.25
    assert json.loads(encode(record)) == record and encode(record).endswith(b"\n")
    failed = make_record(8, "g.png", 1.0, 2.0, 0, None, {}, None, "bad frame: empty frame")
    assert set(KEYS) <= set(failed) and failed["success"] is False and failed["reason"] == "bad frame: empty frame"
    assert failed["world_from_camera"] is None and failed["covariance"] is None and failed["inliers"] == 0
    with pytest.raises(ValueError):
        encode({"x": float("nan")})


# --- sd_notify -------------------------------------------------------------------------------------
def test_notifier_and_startup_extension(tmp_path):
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
        listener.bind(path)
        listener.settimeout(2)
        notify = Notifier(path)
        notify("READY=1")
        assert listener.recv(4096) == b"READY=1"
        with StartupExtender(notify, enabled=True, step_s=0.05):
            time.sleep(0.12)
        messages = []
        listener.settimeout(0.2)
        try:
            while True:
                messages.append(listener.recv(4096))
        except socket.timeout:
            pass
        assert len(messages) >= 2 and all(m == b"EXTEND_TIMEOUT_USEC=100000" for m in messages)
        with StartupExtender(notify, enabled=False):
            pass
        with pytest.raises(socket.timeout):
            listener.recv(4096)
    Notifier("")("READY=1")  # not under systemd: a no-op
    Notifier(str(tmp_path / "gone"))("READY=1")  # systemd gone: no exception


def test_notifier_abstract_socket():
    name = f"hierloc-test-{threading.get_ident()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
        listener.bind("\0" + name)
        listener.settimeout(2)
        Notifier("@" + name)("WATCHDOG=1")
        assert listener.recv(64) == b"WATCHDOG=1"


# --- ROS 2 ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bridge():
    spec = importlib.util.spec_from_file_location("hierloc_bridge", REPO / "deploy" / "ros2" / "hierloc_bridge.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # imports no rclpy: that happens in main()
    return module


def test_ros_message_fields(bridge):
    T = pose_matrix(qvec_to_rotmat([0.5, 0.5, -0.5, 0.5]), [1.0, 2.0, 3.0])
    covariance = np.arange(36, dtype=np.float64).reshape(6, 6)
    result = {"success": True, "world_from_camera": T.tolist(), "num_inliers": 42}
    record = json.loads(encode(make_record(0, "f", 1700000000.123456789, 1700000000.5, 0, result, {}, covariance)))
    fields = bridge.record_to_message_fields(record)
    assert fields["header"] == {"frame_id": "map", "stamp": {"sec": 1700000000, "nanosec": 123457000}}
    assert fields["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 3.0}
    assert fields["pose"]["orientation"] == pytest.approx({"x": 0.5, "y": -0.5, "z": 0.5, "w": 0.5})  # ROS: x y z w
    assert fields["covariance"] == list(range(36))  # row-major, (x y z rx ry rz)
    assert bridge.stamp_of(2.999999) == (2, 999999000) and bridge.stamp_of(3.0) == (3, 0)
    no_covariance = dict(record, covariance=None)
    assert bridge.record_to_message_fields(no_covariance, "world")["covariance"][:2] == [-1.0, 0.0]
    assert bridge.record_to_message_fields(no_covariance, "world")["header"]["frame_id"] == "world"
    failed = json.loads(encode(make_record(1, "g", 1.0, 2.0, 0, None, {}, None, "no valid pose")))
    assert bridge.record_to_message_fields(failed) is None
    with pytest.raises(ValueError, match="schema"):
        bridge.record_to_message_fields({"schema": 2, "success": True})
    with pytest.raises(ValueError, match="6x6"):
        bridge.record_to_message_fields(dict(record, covariance=[[1.0]]))
