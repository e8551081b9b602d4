"""Faults and bad input, round three (issue 28): the new surfaces (bags, trajectories, SfM work
folders, executors, odometry, calibrate) never destroy a recording or pass a wrong map. Each test is
named after the case it holds."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import BagWriter, small_map, texture

S = 10**9
TOPIC = "/cam/image_raw"
INFO = "/cam/camera_info"
K = [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]  # ROS pixel centres: hierloc's PINHOLE 64 48 50 50 32 24


def write_bag(path, frames=3, info=True, D=None, stamps=None, K_matrix=K):
    """A small ROS 1 bag: ``frames`` textured 64x48 images on TOPIC, with a camera_info each."""
    pytest.importorskip("rosbags", reason="the [ros] extra (rosbags) is not installed")
    writer = BagWriter(path, "ros1")
    stamps = stamps or [100 * S + i * S // 2 for i in range(frames)]
    for i, stamp in enumerate(stamps):
        if info:
            writer.camera_info(INFO, stamp, 64, 48, K_matrix, D=() if D is None else D)
        writer.image(TOPIC, stamp, texture(i), "mono8")
    writer.close()
    return path


@pytest.fixture
def bag_and_map(tmp_path):
    bag = write_bag(tmp_path / "run.bag")
    small_map().save(tmp_path / "map")
    return bag, tmp_path / "map"


# --- 1-3: outputs against inputs, one rule for every verb ----------------------------------------
@pytest.mark.parametrize("option", ["--out", "--out-tum", "--report", "--out-bag"])
def test_replay_bag_refuses_out_onto_the_bag(tmp_path, bag_and_map, run_hierloc, option):
    bag, map_path = bag_and_map
    before = bag.read_bytes()
    outputs = {"--out": tmp_path / "poses.jsonl"}
    outputs[option] = bag
    argv = [a for pair in outputs.items() for a in pair]
    status, _, stderr = run_hierloc("replay", "--map", map_path, "--bag", bag, "--image-topic", TOPIC, "--prior", "all", *argv)
    assert status == 2 and f"{option} {bag}: the same file as --bag" in stderr and "Traceback" not in stderr
    assert bag.read_bytes() == before and not (tmp_path / "poses.jsonl").exists()


def test_replay_bag_refuses_outputs_onto_each_other_and_the_map(tmp_path, bag_and_map, run_hierloc):
    bag, map_path = bag_and_map
    out = tmp_path / "poses.jsonl"
    status, _, stderr = run_hierloc(
        "replay", "--map", map_path, "--bag", bag, "--image-topic", TOPIC, "--out", out, "--out-tum", out, "--prior", "all"
    )
    assert status == 2 and "--out-tum" in stderr and "the same file as --out" in stderr
    status, _, stderr = run_hierloc(
        "replay", "--map", map_path, "--bag", bag, "--image-topic", TOPIC, "--out", map_path / "manifest.json", "--prior", "all"
    )
    assert status == 2 and "inside the hierloc map" in stderr
    ros2 = tmp_path / "ros2bag"
    ros2.mkdir()
    (ros2 / "metadata.yaml").write_text("x")
    status, _, stderr = run_hierloc("replay", "--map", map_path, "--bag", ros2, "--image-topic", TOPIC, "--out", ros2 / "p.jsonl")
    assert status == 2 and "inside --bag" in stderr and not (ros2 / "p.jsonl").exists()


def test_serve_refuses_jsonl_onto_the_bag(tmp_path, bag_and_map, run_hierloc):
    bag, map_path = bag_and_map
    before = bag.read_bytes()
    for argv in (["--out", bag], ["--output", f"jsonl:{bag}"], ["--out", tmp_path / "p.jsonl", "--odometry", f"unix:{bag}"]):
        status, _, stderr = run_hierloc(
            "serve", "--map", map_path, "--prior", "all", "--source", f"bag:{bag}?topic={TOPIC}", "--rate", "0", *argv
        )
        assert status == 2 and "the same file as --source" in stderr and "Traceback" not in stderr, stderr
    assert bag.read_bytes() == before


def test_calibrate_refuses_out_onto_the_manifest_or_the_query_list(tmp_path, bag_and_map, run_hierloc):
    _, map_path = bag_and_map
    queries = tmp_path / "queries.txt"
    queries.write_text("x.png PINHOLE 64 48 50 50 32 24\n")
    manifest = (map_path / "manifest.json").read_bytes()
    common = ["calibrate", "--map", map_path, "--images", tmp_path, "--queries", queries]
    status, _, stderr = run_hierloc(*common, "--out", queries)
    assert status == 2 and "the same file as --queries" in stderr
    status, _, stderr = run_hierloc(*common, "--out", tmp_path / "d.yaml", "--report", map_path / "manifest.json")
    assert status == 2 and "inside the hierloc map" in stderr
    status, _, stderr = run_hierloc(*common, "--out", tmp_path / "d.yaml", "--report", tmp_path / "d.yaml")
    assert status == 2 and "--report" in stderr and "the same file as --out" in stderr
    assert queries.read_text() == "x.png PINHOLE 64 48 50 50 32 24\n" and (map_path / "manifest.json").read_bytes() == manifest


def test_calibrate_frames_out_of_range_names_the_bound(tmp_path, bag_and_map, run_hierloc):
    _, map_path = bag_and_map
    queries = tmp_path / "queries.txt"
    queries.write_text("x.png PINHOLE 64 48 50 50 32 24\n")
    for value, bound in (("-1", ">= 0"), ("1000000000", "<= 100000")):
        status, _, stderr = run_hierloc(
            "calibrate", "--map", map_path, "--images", tmp_path, "--queries", queries, "--out", tmp_path / "d.yaml", "--frames", value
        )
        assert status == 2 and f"--frames must be {bound}" in stderr and "Traceback" not in stderr


def test_calibrate_refuses_query_names_outside_images(tmp_path, bag_and_map, run_hierloc):
    _, map_path = bag_and_map
    (tmp_path / "images").mkdir()
    queries = tmp_path / "queries.txt"
    queries.write_text("../secret.png PINHOLE 64 48 50 50 32 24\n")
    status, _, stderr = run_hierloc(
        "calibrate", "--map", map_path, "--images", tmp_path / "images", "--queries", queries, "--out", tmp_path / "d.yaml"
    )
    assert status == 2 and "not a relative path inside --images" in stderr


# --- 4, 10-12: work folders and executors -------------------------------------------------------
def _texture_folder(folder, count=3):
    from helpers import write_png

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        write_png(folder / f"{i:04d}.png", texture(i))
    return folder


def test_sfm_work_deletes_only_what_hierloc_wrote(tmp_path, run_hierloc):
    """A user's COLMAP folder given as --work: nothing in it is deleted or reused (no hierloc marker)."""
    pytest.importorskip("pycolmap")
    images = _texture_folder(tmp_path / "images")
    work = tmp_path / "colmap_project"
    (work / "sparse" / "0").mkdir(parents=True)
    (work / "sparse" / "0" / "cameras.bin").write_bytes(b"user's model")
    (work / "features").mkdir()
    (work / "database.db").write_bytes(b"user's database")
    (work / "pairs.txt").write_text("a.png b.png\n")
    before = sorted(str(p.relative_to(work)) for p in work.rglob("*"))
    status, _, stderr = run_hierloc("map", "build", "--sfm", "--images", images, "--out", tmp_path / "m", "--work", work)
    assert status == 2 and "not a hierloc work folder" in stderr and "database.db" in stderr
    assert sorted(str(p.relative_to(work)) for p in work.rglob("*")) == before
    assert (work / "database.db").read_bytes() == b"user's database"
    # a folder hierloc made (its marker lists what it writes): only those entries go, a user's file stays
    from hierloc.build.sfm import WORK_MARKER, clear_work_dir

    ours = tmp_path / "ours"
    ours.mkdir()
    (ours / WORK_MARKER).write_text(json.dumps({"entries": ["database.db", "sparse"]}))
    (ours / "database.db").write_bytes(b"old")
    (ours / "sparse").mkdir()
    (ours / "notes.txt").write_text("mine")
    (ours / "pairs.txt").write_text("not listed: kept")
    clear_work_dir(ours)
    assert sorted(p.name for p in ours.iterdir()) == sorted([WORK_MARKER, "notes.txt", "pairs.txt"])


def test_work_that_is_a_file_is_refused_by_name(tmp_path, run_hierloc):
    from hierloc.build.graph import run_graph

    work = tmp_path / "work"
    work.write_text("a file")
    with pytest.raises(ValueError, match=r"--work .*work: is a file, not a folder"):
        run_graph([], None, None, None, False, (), False, None, work, {})
    pytest.importorskip("pycolmap")
    images = _texture_folder(tmp_path / "images")
    status, _, stderr = run_hierloc("map", "build", "--sfm", "--images", images, "--out", tmp_path / "m", "--work", work)
    assert status == 2 and "is a file, not a folder" in stderr and "Traceback" not in stderr


def test_damaged_work_results_are_redone_or_named(tmp_path, caplog):
    """A truncated or overwritten result fails its CRC check and is redone; tracks whose done.json
    is garbage are redone; a result damaged after the check is named in the error."""
    from hierloc.build.graph import WorkFolderError, _load, result_complete, tracks_complete, write_result

    path = tmp_path / "features" / "abc.npz"
    write_result(path, keypoints=np.arange(2000, dtype=np.float64).reshape(-1, 2), camera=np.array("PINHOLE 64 48 50 50 32 24"))
    assert result_complete(path)
    data = bytearray(path.read_bytes())
    data[200] ^= 0xFF  # inside the keypoints: the zip directory is intact, the CRC is not
    path.write_bytes(bytes(data))
    assert not result_complete(path)
    path.write_bytes(bytes(data[: len(data) // 2]))
    assert not result_complete(path)
    with pytest.raises(WorkFolderError, match=r"abc.npz: damaged work-folder result"):
        _load(path)
    npy = tmp_path / "wide.npy"
    np.save(npy, np.arange(100))
    assert result_complete(npy)
    npy.write_bytes(npy.read_bytes()[:100])
    assert not result_complete(npy)
    tracks = tmp_path / "tracks" / "k"
    tracks.mkdir(parents=True)
    (tracks / "done.json").write_text("{garbage")
    assert tracks_complete(tracks) is None
    assert "damaged" in caplog.text and str(tracks) in caplog.text


def test_sfm_damaged_features_are_computed_again(tmp_path, caplog):
    pytest.importorskip("pycolmap")
    from hierloc.build.sfm import _ImageFeatures, _load_features, _save_features

    f = _ImageFeatures("a.png", 64, 48, np.zeros((5, 2)), np.zeros((5, 128), np.uint8), np.ones(5))
    _save_features(tmp_path, 0, f, "digest-a")
    assert _load_features(tmp_path, 0, "a.png", "digest-a") is not None
    assert _load_features(tmp_path, 0, "a.png", "digest-b") is None  # another image's content: redone
    path = tmp_path / "features" / "000000.npz"
    path.write_bytes(path.read_bytes()[:300])
    assert _load_features(tmp_path, 0, "a.png", "digest-a") is None
    assert "000000.npz: damaged" in caplog.text


def test_ray_address_unreachable_fails_fast_in_one_line(tmp_path, run_hierloc, monkeypatch):
    import socket

    from hierloc.build import executors

    with pytest.raises(ValueError, match=r"--ray-address 127.0.0.1:1: cannot connect"):
        executors.check_ray_address("127.0.0.1:1")

    def silent(*_, **kwargs):
        raise socket.timeout("timed out")

    monkeypatch.setattr(socket, "create_connection", silent)
    with pytest.raises(ValueError, match=r"no answer within 10 s"):
        executors.check_ray_address("10.255.255.1:6379")
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        executors.check_ray_address("nowhere")
    monkeypatch.undo()
    pytest.importorskip("ray")
    started = __import__("time").monotonic()
    status, _, stderr = run_hierloc(
        "map",
        "build",
        "--colmap",
        tmp_path,
        "--images",
        tmp_path,
        "--out",
        tmp_path / "m",
        "--executor",
        "ray",
        "--ray-address",
        "127.0.0.1:1",
    )
    assert status == 2 and "Traceback" not in stderr and __import__("time").monotonic() - started < 30


@pytest.mark.slow
def test_sigterm_stops_the_workers_of_a_build(dataset, tmp_path):
    """SIGTERM to ``map build --workers 2``: the build ends (143), and its workers, the forkserver and
    the resource tracker end with it (they lived on for 18 minutes before)."""
    import shutil
    import signal
    import subprocess
    import sys
    import time

    psutil = pytest.importorskip("psutil")
    root = dataset("templering")
    command = [sys.executable, "-m", "hierloc.cli.main", "map", "build", "--colmap", str(root / "map"), "--images", str(root / "images")]
    command += ["--out", str(tmp_path / "m"), "--workers", "2", "--no-retrieval", "-q"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    parent = psutil.Process(process.pid)
    deadline = time.monotonic() + 90
    children = []
    while time.monotonic() < deadline and process.poll() is None:
        children = parent.children(recursive=True)
        if len(children) >= 4:  # the resource tracker, the forkserver and two workers
            break
        time.sleep(0.1)
    assert len(children) >= 4, f"the build never started its workers: {[c.cmdline() for c in children]}"
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=60) == 143
    time.sleep(1.0)
    alive = [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    for child in alive:
        child.kill()
    assert not alive, [c.cmdline() for c in alive]
    assert not (tmp_path / "m").exists()
    shutil.rmtree(tmp_path, ignore_errors=True)


# --- 5, 13, 14: degenerate input refused where it enters -----------------------------------------
def test_camera_info_nan_or_absurd_distortion_is_refused(tmp_path, bag_and_map, run_hierloc):
    _, map_path = bag_and_map
    for name, kwargs, expected in [
        ("nan_k", {"K_matrix": [[50.0, 0, float("nan")], [0, 50.0, 23.5], [0, 0, 1]]}, "camera_info K is not finite"),
        ("nan_d", {"D": [float("nan"), 0, 0, 0, 0]}, "camera_info D is not finite"),
        ("huge_d", {"D": [1e6, 0, 0, 0, 0]}, "is absurd"),
        ("folding_d", {"D": [-40.0, 0, 0, 0, 0]}, "refused as absurd"),
    ]:
        bag = write_bag(tmp_path / f"{name}.bag", **kwargs)
        status, _, stderr = run_hierloc(
            "replay", "--map", map_path, "--bag", bag, "--image-topic", TOPIC, "--out", tmp_path / f"{name}.jsonl"
        )
        assert status == 2 and expected in stderr and "Traceback" not in stderr, (name, stderr)
        assert f"{bag}: {INFO}" in stderr  # the bag and the topic named (item 14)


def test_calibration_with_absurd_distortion_is_refused(tmp_path):
    from hierloc.formats.calibration import read_calibration

    path = tmp_path / "cal.yaml"
    path.write_text(
        "image_width: 64\nimage_height: 48\ncamera_matrix: {rows: 3, cols: 3, data: [50, 0, 31.5, 0, 50, 23.5, 0, 0, 1]}\n"
        "distortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [5e4, 0, 0, 0, 0]}\n"
    )
    with pytest.raises(ValueError, match=r"cal.yaml: distortion_coefficients .* absurd"):
        read_calibration(path)


def test_degenerate_map_is_never_written_and_verify_says_so(tmp_path, run_hierloc):
    """A build whose images give no 3D point writes nothing; ``map verify`` of a 2-point map fails."""
    images = _texture_folder(tmp_path / "images", count=3)
    for i, name in enumerate(sorted(p.name for p in images.iterdir())):
        (images / name).rename(images / f"{100 + i}.000000.png")
    trajectory = tmp_path / "trajectory.tum"
    trajectory.write_text("".join(f"{100 + i}.0 {0.5 * i} 0 0 0 0 0 1\n" for i in range(3)))
    out = tmp_path / "m"
    status, _, stderr = run_hierloc(
        "map", "build", "--images", images, "--trajectory", trajectory, "--trajectory-format", "tum",
        "--camera", "PINHOLE 64 48 50 50 32 24", "--out", out, "--no-retrieval",
    )  # fmt: skip
    assert status == 2 and "degenerate map" in stderr and "not written" in stderr, stderr
    assert not out.exists()
    small_map(num_points=2).save(tmp_path / "tiny")
    status, stdout, stderr = run_hierloc("map", "verify", tmp_path / "tiny")
    assert status == 2 and "degenerate map: 2 point(s)" in stderr and "OK" not in stdout
    small_map().save(tmp_path / "fine")
    assert run_hierloc("map", "verify", tmp_path / "fine")[0] == 0


def test_duplicate_bag_stamps_refused_before_any_work(tmp_path, run_hierloc):
    bag = write_bag(tmp_path / "dup.bag", stamps=[100 * S, 100 * S + S // 2, 100 * S + S // 2])
    status, _, stderr = run_hierloc("replay", "--map", tmp_path, "--bag", bag, "--image-topic", TOPIC, "--out", tmp_path / "p.jsonl")
    # the bag is read before the map: the duplicate is named with its message, not "keyframe names are not unique"
    from hierloc.formats.rosbag import BagError, BagFrames

    with pytest.raises(BagError, match=r"dup.bag: /cam/image_raw: message 2 has the header stamp 100.500000000 s .*duplicate"):
        list(BagFrames(bag, TOPIC))
    assert status == 2 and "not unique" not in stderr


def test_nan_tf_static_is_refused_as_not_finite(tmp_path):
    pytest.importorskip("rosbags")
    from hierloc.formats.rosbag import BagError, PoseSource, PoseSpec

    writer = BagWriter(tmp_path / "tf.bag", "ros1")
    T = np.eye(4)
    T[0, 3] = float("nan")
    writer.tf(100 * S, "map", "camera_optical", T, static=True)
    writer.image(TOPIC, 100 * S, texture(0), "mono8")
    writer.close()
    from hierloc.formats.rosbag import Bag

    with pytest.raises(BagError, match=r"tf.bag: /tf_static map -> camera_optical: the transform is not finite") as caught:
        PoseSource(Bag(tmp_path / "tf.bag"), PoseSpec.parse("tf:map:camera_optical"))
    assert "near" not in str(caught.value)


def test_kitti_rotations_not_orthonormal_refused_with_the_line(tmp_path):
    from hierloc.formats.trajectory import read_kitti_trajectory

    good = "1 0 0 0 0 1 0 0 0 0 1 0\n"
    sheared = "1 0.1 0 0 0 1 0 0 0 0 1 0\n"  # det 1: the old check passed it
    path = tmp_path / "poses.txt"
    path.write_text(good + sheared)
    with pytest.raises(ValueError, match=r"poses.txt:2: the 3x3 part is not a rotation"):
        read_kitti_trajectory(path)
    path.write_text(good + "-1 0 0 0 0 1 0 0 0 0 1 0\n")  # a reflection
    with pytest.raises(ValueError, match=r"poses.txt:2: the 3x3 part is not a rotation"):
        read_kitti_trajectory(path)
    path.write_text(good * 2)
    assert len(read_kitti_trajectory(path)) == 2


def test_align_file_missing_or_bad_refused_before_any_work(tmp_path, run_hierloc):
    pytest.importorskip("pycolmap")
    images = _texture_folder(tmp_path / "images")
    common = ["map", "build", "--sfm", "--images", images, "--out", tmp_path / "m", "--work", tmp_path / "w"]
    status, _, stderr = run_hierloc(*common, "--align", tmp_path / "nope.csv")
    assert status == 2 and "--align" in stderr and "nope.csv" in stderr
    bad = tmp_path / "positions.csv"
    bad.write_text("name,x,y,z\n0000.png 1 2 3\n0001.png 1 two 3\n")
    status, _, stderr = run_hierloc(*common, "--align", bad)
    assert status == 2 and "positions.csv:3: expected 'name x y z'" in stderr
    assert not (tmp_path / "w" / "features").exists()  # refused before a feature was computed


def test_image_list_names_outside_images_refused(tmp_path, run_hierloc):
    images = _texture_folder(tmp_path / "images")
    (tmp_path / "secret.png").write_bytes((images / "0000.png").read_bytes())
    trajectory = tmp_path / "t.tum"
    trajectory.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    for name in ("../secret.png", str(tmp_path / "secret.png")):
        listing = tmp_path / "rgb.txt"
        listing.write_text(f"1.0 0000.png\n2.0 {name}\n")
        status, _, stderr = run_hierloc(
            "map", "build", "--images", images, "--trajectory", trajectory, "--trajectory-format", "tum", "--image-list", listing,
            "--camera", "PINHOLE 64 48 50 50 32 24", "--out", tmp_path / "m",
        )  # fmt: skip
        assert status == 2 and "rgb.txt:2:" in stderr and "not a relative path inside --images" in stderr, stderr


# --- 7 and the two older ones: sources --------------------------------------------------------
def test_serve_exits_non_zero_when_the_bag_source_fails_midway(tmp_path, run_hierloc):
    bag = write_bag(tmp_path / "broken.bag", stamps=[100 * S, 101 * S, 101 * S])  # the third fails (a duplicate stamp)
    small_map().save(tmp_path / "map")
    out = tmp_path / "poses.jsonl"
    status, _, stderr = run_hierloc(
        "serve", "--map", tmp_path / "map", "--prior", "all", "--source", f"bag:{bag}?topic={TOPIC}", "--rate", "0", "--out", out
    )
    assert status == 1 and "the source failed" in stderr and "duplicate stamps" in stderr
    assert len(out.read_text().splitlines()) == 2  # the frames before the failure are served and kept


def test_fifo_in_a_played_image_folder_is_skipped(tmp_path):
    import os

    from hierloc.images import read_image
    from hierloc.serve.sources import open_source

    folder = _texture_folder(tmp_path / "frames", count=2)
    os.mkfifo(folder / "0005.png")
    with pytest.raises(ValueError, match=r"0005.png: cannot read image \(not a regular file"):
        read_image(folder / "0005.png")  # refused without opening it (opening a FIFO blocks)
    for spec in (str(folder), str(folder / "%04d.png")):
        source = open_source(spec, rate=0)
        assert [p.name for p in source.paths] == ["0000.png", "0001.png"]


def test_absurd_sequence_width_refused(tmp_path):
    from hierloc.serve.sources import SourceError, open_source

    _texture_folder(tmp_path / "frames", count=1)
    for width in ("99999999999999999999", "21", "00"):
        with pytest.raises(SourceError, match="the number's width must be 1 to 20 digits"):
            open_source(str(tmp_path / "frames" / f"%0{width}d.png"))


def test_counts_and_times_are_bounded_with_the_bound_in_the_message(tmp_path, bag_and_map, run_hierloc):
    bag, map_path = bag_and_map
    (tmp_path / "drop").mkdir()
    watch = [
        "serve",
        "--map",
        map_path,
        "--camera",
        "PINHOLE 64 48 50 50 32 24",
        "--watch",
        tmp_path / "drop",
        "--out",
        tmp_path / "p.jsonl",
    ]
    played = ["serve", "--map", map_path, "--source", f"bag:{bag}?topic={TOPIC}", "--out", tmp_path / "p.jsonl"]
    for command, flag, value, bound in [
        (watch, "--poll", "1e9", "<= 3600"),
        (watch, "--idle-exit", "1e12", "<= 2.592e+06"),
        (watch, "--max-frames", "10000000000000", "<= 1e+12"),
        (played, "--rate", "1e7", "<= 10000"),
        (played, "--budget", "1e9", "<= 60000"),
    ]:
        status, _, stderr = run_hierloc(*command, flag, value)
        assert status == 2 and f"{flag} must be {bound}" in stderr, (flag, stderr)
    status, _, stderr = run_hierloc(
        "replay",
        "--map",
        map_path,
        "--bag",
        bag,
        "--image-topic",
        TOPIC,
        "--gt",
        "tf:map:cam",
        "--max-pose-gap",
        "1e9",
        "--out",
        tmp_path / "p.jsonl",
    )
    assert status == 2 and "--max-pose-gap must be > 0 and <= 60 seconds" in stderr


def test_map_build_refuses_out_or_work_onto_its_inputs(tmp_path, run_hierloc):
    images = _texture_folder(tmp_path / "images")
    trajectory = tmp_path / "t.tum"
    trajectory.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    common = [
        "map",
        "build",
        "--images",
        images,
        "--trajectory",
        trajectory,
        "--trajectory-format",
        "tum",
        "--camera",
        "PINHOLE 64 48 50 50 32 24",
    ]
    status, _, stderr = run_hierloc(*common, "--out", tmp_path / "m", "--work", trajectory)
    assert status == 2 and "--work" in stderr and "the same file as --trajectory" in stderr
    status, _, stderr = run_hierloc(*common, "--out", tmp_path / "m", "--work", tmp_path / "m" / "work")
    assert status == 2 and "one inside the other" in stderr
    status, _, stderr = run_hierloc(*common, "--out", tmp_path)
    assert status == 2 and "holds --images" in stderr or "not a hierloc map" in stderr
    assert trajectory.read_text().startswith("1.0")
