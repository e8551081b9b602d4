"""Fuzz the input surfaces added in issues 19-22 (issue 28): bag messages (camera_info, raw and
compressed images, whole bag files), trajectory files (TUM, KITTI), work-folder results (a
build's ``.npz``/``.npy``/``done.json``, SfM features) and odometry datagrams. Seeded, a few
hundred cases each (a failure names its case and reproduces).

The contract, as tests/test_fuzz_inputs.py: a clean error of the reader's own type (naming the
file, the bag and topic, or the datagram's problem), or a result that holds every invariant the
rest of hierloc relies on (finite cameras and poses, rotations that are rotations, stamps that
increase, images of the size they claim); never another exception, never a hang."""

from __future__ import annotations

import json
import math
import random
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from helpers import mutate_bytes, texture

from hierloc.formats.inputs import check_camera

CASES = 250
HOSTILE = [float("nan"), float("inf"), -float("inf"), -1.0, 0.0, 1e308, -1e308, 1e-300, 2.0**70, 1e6, -40.0]


def _rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return bool(np.isfinite(T).all() and np.allclose(R.T @ R, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0)


# --- bag messages --------------------------------------------------------------------------------
def _camera_info(rng: random.Random) -> SimpleNamespace:
    k = [500.0, 0.0, 319.5, 0.0, 505.0, 239.5, 0.0, 0.0, 1.0]
    d = [0.1, -0.2, 0.001, 0.002, 0.0]
    r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    p = [500.0, 0.0, 319.5, 0.0, 0.0, 505.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
    fields = {"k": k, "d": d, "r": r, "p": p, "width": 640, "height": 480, "distortion_model": "plumb_bob"}
    for _ in range(rng.randint(1, 3)):
        key = rng.choice(sorted(fields))
        if isinstance(fields[key], list):
            action = rng.randrange(4)
            if action <= 1 and fields[key]:
                fields[key][rng.randrange(len(fields[key]))] = rng.choice(HOSTILE)
            elif action == 2:
                fields[key] = fields[key][: rng.randrange(len(fields[key]) + 1)]
            else:
                fields[key] = fields[key] + [rng.choice(HOSTILE)] * rng.randint(1, 10)
        elif key == "distortion_model":
            fields[key] = rng.choice(["plumb_bob", "rational_polynomial", "equidistant", "", "fisheye", "x" * 300])
        else:
            fields[key] = rng.choice([0, -1, 1, 2**31, 640, 1 << 20])
    fields = {name: np.asarray(value, np.float64) if isinstance(value, list) else value for name, value in fields.items()}
    return SimpleNamespace(binning_x=0, binning_y=0, **fields)


def test_fuzz_camera_info_messages():
    from hierloc.formats.rosbag import BagError, undistorter_from_camera_info

    rng = random.Random(2801)
    taken = 0
    for case in range(CASES):
        info = _camera_info(rng)
        if info.width * info.height > (1 << 22):
            info.width, info.height = 640, 480  # the maps of a gigapixel camera: memory, not a parser test
        try:
            undistorter = undistorter_from_camera_info(info, "run.bag: /cam/camera_info")
        except BagError as error:
            assert "run.bag: /cam/camera_info" in str(error) and len(str(error)) < 1500, f"case {case}: {error}"
            continue
        taken += 1
        camera = undistorter.camera
        check_camera(camera, f"case {case}")
        assert all(math.isfinite(v) for v in camera.params), f"case {case}: {camera}"
        if undistorter.maps is not None:
            image = undistorter(np.full((info.height, info.width), 128, np.uint8))
            assert image.shape == (info.height, info.width)
            assert np.mean(image > 0) >= 0.5, f"case {case}: the undistorted image is mostly outside the camera's"
    assert taken > 10  # the mutations leave valid ones too: the check is not "refuse everything"


def test_fuzz_image_messages():
    from hierloc.formats.rosbag import compressed_image_gray, raw_image_gray

    rng = random.Random(2802)
    gray = texture(0, (24, 32))
    ok, png = cv2.imencode(".png", gray)
    ok2, jpeg = cv2.imencode(".jpg", gray)
    assert ok and ok2
    for case in range(CASES):
        encoding = rng.choice(["mono8", "bgr8", "rgba8", "mono16", "16UC1", "bayer_rggb8", "", "mono8\0"])
        channels = {"bgr8": 3, "rgba8": 4, "mono16": 2, "16UC1": 2}.get(encoding, 1)
        width, height = rng.choice([(32, 24), (0, 24), (32, -1), (1 << 16, 1 << 16), (33, 24)])
        step = rng.choice([width * channels, width * channels - 1, 0, 10**9, width * channels + 7])
        data = mutate_bytes(rng, bytes(np.repeat(gray.reshape(-1), channels)))
        msg = SimpleNamespace(
            encoding=encoding, width=width, height=height, step=step, is_bigendian=rng.randrange(2), data=np.frombuffer(data, np.uint8)
        )
        try:
            image = raw_image_gray(msg, max_pixels=1 << 22)
        except ValueError as error:
            assert len(str(error)) < 1500, f"case {case}"
        else:
            assert image.dtype == np.uint8 and image.shape == (height, width), f"case {case}: {image.shape} for {width}x{height}"
        compressed = SimpleNamespace(
            format=rng.choice(["png", "jpeg", "rgb8; compressedDepth"]),
            data=np.frombuffer(mutate_bytes(rng, rng.choice([png, jpeg]).tobytes()), np.uint8),
        )
        try:
            image = compressed_image_gray(compressed, max_pixels=1 << 22)
        except ValueError as error:
            assert len(str(error)) < 1500, f"case {case}"
        else:
            assert image.dtype == np.uint8 and image.ndim == 2 and image.size > 0


def test_fuzz_bag_files(tmp_path):
    """A small ROS 1 bag, its bytes mutated: a BagError (a ValueError) naming the bag, or frames
    whose images are the size their camera says."""
    pytest.importorskip("rosbags")
    from helpers import BagWriter

    from hierloc.formats.rosbag import BagFrames

    S = 10**9
    writer = BagWriter(tmp_path / "base.bag", "ros1")
    for i in range(3):
        writer.camera_info("/cam/camera_info", 100 * S + i * S, 32, 24, [[20, 0, 15.5], [0, 20, 11.5], [0, 0, 1]])
        writer.image("/cam/image_raw", 100 * S + i * S, texture(i, (24, 32)), "mono8")
    writer.close()
    base = (tmp_path / "base.bag").read_bytes()
    rng = random.Random(2803)
    for case in range(60):  # each opens a bag: slower than a parser call
        path = tmp_path / f"case{case}.bag"
        path.write_bytes(mutate_bytes(rng, base))
        try:
            frames = list(BagFrames(path, "/cam/image_raw"))
        except ValueError as error:
            assert str(path) in str(error) or "case" in str(error), f"case {case}: the error does not name the bag: {error}"
            continue
        for frame in frames:
            if frame.image is not None:
                assert frame.image.shape == (frame.camera.height, frame.camera.width)
        path.unlink()


# --- trajectory files ----------------------------------------------------------------------------
TOKENS = ["nan", "inf", "-1", "0", "1e308", "2", "-0", "", "x", "1e-400", "0.1", "99999999999999999999"]


def _mutate_text(rng: random.Random, text: str) -> bytes:
    if rng.random() < 0.4:
        return mutate_bytes(rng, text.encode())
    lines = text.splitlines()
    index = rng.randrange(len(lines))
    action = rng.randrange(4)
    if action <= 1:
        tokens = lines[index].split(" ")
        tokens[rng.randrange(len(tokens))] = rng.choice(TOKENS)
        lines[index] = " ".join(tokens)
    elif action == 2:
        lines.insert(rng.randrange(len(lines) + 1), lines[index])
    else:
        del lines[index]
    return ("\n".join(lines) + "\n").encode()


def test_fuzz_trajectory_files(tmp_path):
    from hierloc.formats.trajectory import read_kitti_trajectory, read_tum_trajectory
    from hierloc.geometry import pose_matrix, qvec_to_rotmat

    rng = random.Random(2804)
    poses = [
        pose_matrix(
            qvec_to_rotmat(np.array([1.0, 0.1 * i, 0.05, -0.02 * i]) / np.linalg.norm([1.0, 0.1 * i, 0.05, -0.02 * i])), [i, 0.5 * i, 0]
        )
        for i in range(5)
    ]
    kitti = "".join(" ".join(f"{v:.9f}" for v in T[:3].reshape(-1)) + "\n" for T in poses)
    tum = "".join(f"{100 + i}.5 {i} {0.5 * i} 0 0.1 0.05 0.02 0.99\n" for i in range(5))
    for case in range(CASES):
        for name, text, read in (("kitti.txt", kitti, read_kitti_trajectory), ("traj.tum", tum, read_tum_trajectory)):
            path = tmp_path / name
            data = _mutate_text(rng, text)
            path.write_bytes(data)
            try:
                result = read(path)
            except ValueError as error:
                assert str(path) in str(error) and len(str(error)) < 1500, f"case {case}: {error}\n{data[:200]!r}"
                continue
            matrices = result if name == "kitti.txt" else [T for _, T in result]
            assert matrices and all(_rigid(T) for T in matrices), f"case {case}: a pose that is not rigid passed\n{data[:300]!r}"
            if name == "traj.tum":
                stamps = [t for t, _ in result]
                assert all(math.isfinite(t) for t in stamps) and all(b > a for a, b in zip(stamps, stamps[1:])), f"case {case}"


# --- work-folder results -------------------------------------------------------------------------
def test_fuzz_work_folder_results(tmp_path):
    """A build's task results damaged on disk: refused by the check before reuse (redone), or read
    back whole; a damaged one that passes is read or named (WorkFolderError), never a traceback."""
    from hierloc.build.graph import WorkFolderError, _load, _load_array, result_complete, tracks_complete, write_result

    rng = random.Random(2805)
    arrays = {
        "keypoints": np.arange(400, dtype=np.float64).reshape(-1, 2),
        "descriptors": np.arange(128 * 10, dtype=np.uint8).reshape(10, 128),
    }
    write_result(tmp_path / "base.npz", **arrays, camera=np.array("PINHOLE 64 48 50 50 32 24"))
    npz = (tmp_path / "base.npz").read_bytes()
    np.save(tmp_path / "base.npy", np.arange(60, dtype=np.int64).reshape(-1, 2))
    npy = (tmp_path / "base.npy").read_bytes()
    tracks = tmp_path / "tracks"
    tracks.mkdir()
    for name in ("obs_track", "obs_image", "obs_keypoint", "order"):
        np.save(tracks / f"{name}.npy", np.arange(6, dtype=np.int64))
    np.save(tracks / "obs_xy.npy", np.zeros((6, 2)))
    np.save(tracks / "starts.npy", np.array([0, 3, 6]))
    np.savez(tracks / "geometry.npz", K=np.eye(3))
    done = json.dumps({"tracks": 2, "observations": 6, "conflicts": 0, "union_s": 0.1})
    assert tracks_complete(tracks) is None  # no done.json yet
    for case in range(CASES):
        path = tmp_path / "case.npz"
        path.write_bytes(mutate_bytes(rng, npz))
        if result_complete(path):
            try:
                loaded = _load(path)
            except WorkFolderError as error:
                assert str(path) in str(error)
            else:
                assert set(loaded) >= {"keypoints", "descriptors"} or set(loaded) <= {"keypoints", "descriptors", "camera"}
        path = tmp_path / "case.npy"
        path.write_bytes(mutate_bytes(rng, npy))
        if result_complete(path):
            try:
                _load_array(path)
            except WorkFolderError as error:
                assert str(path) in str(error)
        (tracks / "done.json").write_bytes(mutate_bytes(rng, done.encode()) if rng.random() < 0.8 else done.encode())
        summary = tracks_complete(tracks)
        if summary is not None:
            assert summary["tracks"] == 2 and summary["observations"] == 6, f"case {case}: a summary that disagrees with its files"


def test_fuzz_sfm_features_results(tmp_path):
    from hierloc.build.sfm import _ImageFeatures, _load_features, _save_features

    rng = random.Random(2806)
    features = _ImageFeatures("a.png", 64, 48, np.full((8, 2), 3.0), np.zeros((8, 128), np.uint8), np.ones(8))
    _save_features(tmp_path, 0, features, "digest")
    path = tmp_path / "features" / "000000.npz"
    base = path.read_bytes()
    for case in range(CASES):
        path.write_bytes(mutate_bytes(rng, base))
        loaded = _load_features(tmp_path, 0, "a.png", "digest")
        if loaded is not None:
            assert loaded.keypoints.shape == (len(loaded.descriptors), 2) and np.isfinite(loaded.keypoints).all(), f"case {case}"


# --- odometry datagrams --------------------------------------------------------------------------
def test_fuzz_odometry_datagrams():
    from hierloc.serve.odometry import OdometryError, parse_measurement

    rng = random.Random(2807)
    message = {
        "schema": "hierloc-odometry",
        "version": 1,
        "stamp": 12.5,
        "translation": [0.1, 0.0, 0.02],
        "quaternion_wxyz": [1, 0, 0, 0.01],
    }
    values = [None, True, "1", [], {}, [1, 2], float("nan"), 1e308, -1, 0, 2**70, "hierloc-odometry", [0, 0, 0, 0], [1, 2, 3, 4, 5]]
    accepted = 0
    for case in range(CASES * 2):
        if rng.random() < 0.5:
            data = mutate_bytes(rng, json.dumps(message).encode())
        else:
            changed = json.loads(json.dumps(message))
            key = rng.choice(sorted(changed))
            if rng.random() < 0.2:
                del changed[key]
            else:
                changed[key] = rng.choice(values)
            data = json.dumps(changed, allow_nan=True).encode()
        try:
            stamp, T = parse_measurement(data)
        except OdometryError as error:
            assert len(str(error)) < 1500, f"case {case}"
            continue
        accepted += 1
        assert math.isfinite(stamp) and _rigid(T), f"case {case}: {data[:200]!r}"
    assert accepted > 0
