"""Executors (issue 22): the same map on any executor and worker count, resume after a kill at
each stage, retries of raising tasks and dead workers, reported by name."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO

from hierloc.build.builder import build_map
from hierloc.build.executors import FAULT_ENV, PoolExecutor, SerialExecutor, Task, TaskError, make_executor, task_seed
from hierloc.cli.main import main
from hierloc.formats.colmap import read_model, write_model
from hierloc.map import Keyframe

NUM_IMAGES = 5  # templering's first views: a map of ~1,000 points in seconds


# --- executors on their own ----------------------------------------------------------------------
def seed_tasks(count: int) -> list[Task]:
    # a hierloc function as the task: importable by name in any worker
    return [Task(f"t:{i}", task_seed, (f"value {i}",)) for i in range(count)]


def test_results_come_back_in_task_order():
    expected = [task_seed(f"value {i}") for i in range(12)]
    with SerialExecutor(progress=False) as serial:
        assert serial.run("stage", seed_tasks(12)) == expected
    with PoolExecutor(2, progress=False) as pool:
        assert pool.run("stage", seed_tasks(12)) == expected
        assert pool.worker_peak_rss_mb > 0


def test_raising_task_is_retried_then_reported_by_name(monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "raise:t:5")
    with PoolExecutor(2, retries=2, progress=False) as pool:
        with pytest.raises(TaskError, match=r"stage: task t:5 failed 3 times; last: RuntimeError: fault injected"):
            pool.run("stage", seed_tasks(8))
        assert pool.retried == ["t:5 (RuntimeError: fault injected by HIERLOC_TASK_FAULT)"] * 2


def test_task_that_fails_once_is_retried_and_recorded(tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, f"raise:t:3@{tmp_path / 'fired'}")
    with SerialExecutor(progress=False) as serial:
        assert serial.run("stage", seed_tasks(6)) == [task_seed(f"value {i}") for i in range(6)]
        assert serial.report()["tasks_retried"] == ["t:3 (RuntimeError: fault injected by HIERLOC_TASK_FAULT)"]


def test_dead_worker_task_is_retried_on_a_new_pool(tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, f"exit:t:4@{tmp_path / 'fired'}")
    with PoolExecutor(2, progress=False) as pool:
        assert pool.run("stage", seed_tasks(10)) == [task_seed(f"value {i}") for i in range(10)]
        assert pool.pool_rebuilds == 1
        assert any(entry.startswith("t:4 (its worker died") for entry in pool.retried)


def test_bad_input_is_reported_at_once_not_retried():
    with SerialExecutor(progress=False) as serial:
        with pytest.raises(TaskError, match=r"stage: task parse:x failed: ValueError: invalid literal"):
            serial.run("stage", [Task("parse:x", int, ("x",))])
        assert serial.retried == []


def test_executor_options_are_checked():
    with pytest.raises(ValueError, match="--workers: must be >= 1, got 0"):
        make_executor("local", 0)
    with pytest.raises(ValueError, match="--executor: must be one of local, ray"):
        make_executor("dask", 2)
    with pytest.raises(ValueError, match="--ray-address needs --executor ray"):
        make_executor("local", 2, "auto")
    assert isinstance(make_executor("local", 1), SerialExecutor)


def test_cli_refuses_bad_workers(tmp_path, capsys):
    status = main(["map", "build", "--colmap", str(tmp_path), "--images", str(tmp_path), "--out", str(tmp_path / "m"), "--workers", "0"])
    assert status == 2
    assert "--workers: must be >= 1, got 0" in capsys.readouterr().err


# --- the map on any executor ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def few_images(dataset):
    root = dataset("templering")
    model = read_model(root / "map")
    chosen = sorted(model.images.items())[:NUM_IMAGES]
    return [
        Keyframe(image.name, root / "images" / image.name, model.cameras[image.camera_id], image.world_from_camera) for _, image in chosen
    ]


def array_hashes(built, folder) -> dict:
    built.save(folder)
    return json.loads((folder / "manifest.json").read_text())["arrays"]


@pytest.fixture(scope="module")
def reference(few_images, tmp_path_factory):
    """The serial build without global descriptors (the resume tests' reference)."""
    built, stats = build_map(few_images, progress=False, workers=1, retrieval=False)
    assert built.num_points > 500
    return array_hashes(built, tmp_path_factory.mktemp("ref") / "map"), stats


@pytest.mark.slow
def test_same_map_serial_pool_and_ray(few_images, tmp_path, monkeypatch):
    """Every array's sha256 equal, global descriptors included; the pool's build loses a worker
    and Ray's a task on the way (retried, and reported by name)."""
    serial, stats = build_map(few_images, progress=False, workers=1)
    assert stats["executor"] == "serial" and stats["tasks_features"] == NUM_IMAGES and serial.has("keyframe_global_pca")
    hashes = array_hashes(serial, tmp_path / "serial")
    monkeypatch.setenv(FAULT_ENV, f"exit:features:templeR0006.png@{tmp_path / 'pool-fault'}")
    pooled, pool_stats = build_map(few_images, progress=False, workers=2)
    assert pool_stats["executor"] == "local" and pool_stats["workers"] == 2
    assert any(entry.startswith("features:templeR0006.png (its worker died") for entry in pool_stats["tasks_retried"])
    assert array_hashes(pooled, tmp_path / "pool") == hashes
    pytest.importorskip("ray", reason='Ray is not installed (extra [cluster]: pip install "hierloc[cluster]")')
    monkeypatch.setenv(FAULT_ENV, f"raise:match:*@{tmp_path / 'ray-fault'}")
    ray_map, ray_stats = build_map(few_images, progress=False, workers=2, executor="ray")
    assert ray_stats["executor"] == "ray"
    assert len(ray_stats["tasks_retried"]) == 1 and ray_stats["tasks_retried"][0].startswith("match:")
    assert array_hashes(ray_map, tmp_path / "ray") == hashes


# Per stage, a task to fail (a prefix: the first task of the stage that runs) and the stage before
# it that must be reused whole.
STAGES = {
    "features": "features:templeR0004.png",  # one image: the others' features are kept
    "match": "match:*",
    "wide_pairs": "wide-pairs:*",
    "tracks": "tracks",
    "triangulate": "triangulate:*",
    "assembly": "assembly",
}
ORDER = list(STAGES)


@pytest.mark.parametrize("stage", ORDER)
def test_resume_after_a_failure_at_each_stage(few_images, reference, stage, tmp_path, monkeypatch):
    work = tmp_path / "work"
    monkeypatch.setenv(FAULT_ENV, f"raise:{STAGES[stage]}")
    # a task's failure is a TaskError naming it; the assembly runs in the driver and raises its own
    with pytest.raises((TaskError, RuntimeError), match="fault injected") as failure:
        build_map(few_images, progress=False, workers=1, work_dir=work, retrieval=False)
    assert stage == "assembly" or STAGES[stage].rstrip("*") in str(failure.value)
    monkeypatch.delenv(FAULT_ENV)
    built, stats = build_map(few_images, progress=False, workers=1, work_dir=work, retrieval=False)
    assert array_hashes(built, tmp_path / "map") == reference[0]
    for before in ORDER[: ORDER.index(stage)]:
        if before != "assembly":  # every task of the stages before was kept
            assert stats[f"tasks_{before}_reused"] == stats[f"tasks_{before}"] > 0, before
    if stage == "features":  # every image but the failing one (the others ran before its retries ran out)
        assert stats["tasks_features_reused"] == NUM_IMAGES - 1
        # a result a power cut left empty (written without an fsync) is redone, not read
        sorted((work / "features").glob("*.npz"))[0].write_bytes(b"")
        built, stats = build_map(few_images, progress=False, workers=1, work_dir=work, retrieval=False)
        assert stats["tasks_features_reused"] == NUM_IMAGES - 1 and stats["tasks_match_reused"] == stats["tasks_match"]
        assert array_hashes(built, tmp_path / "again") == reference[0]
    elif stage != "assembly":  # the failing stage is redone whole (its first task failed)
        assert stats[f"tasks_{stage}_reused"] == 0


@pytest.mark.slow
def test_killed_build_resumes_from_its_work_dir(dataset, few_images, reference, tmp_path):
    """A real kill: the build's own process exits in the middle of matching (``exit``, serial),
    and ``hierloc map build`` started again with the same --work finishes the map."""
    root = dataset("templering")
    model = read_model(root / "map")
    names = {kf.name for kf in few_images}
    model.images = {i: image for i, image in model.images.items() if image.name in names}
    write_model(model, tmp_path / "model")
    command = [
        sys.executable,
        "-m",
        "hierloc.cli.main",
        "map",
        "build",
        "--colmap",
        str(tmp_path / "model"),
        "--images",
        str(root / "images"),
    ]
    command += ["--out", str(tmp_path / "map"), "--work", str(tmp_path / "work"), "--workers", "1", "--no-retrieval", "-q"]
    env = {**os.environ, FAULT_ENV: "exit:match:*"}
    killed = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True)
    assert killed.returncode == 17 and not (tmp_path / "map").exists()
    assert len(list((tmp_path / "work" / "features").glob("*.npz"))) == NUM_IMAGES
    env.pop(FAULT_ENV)
    finished = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True)
    assert finished.returncode == 0, finished.stderr
    hashes = json.loads((tmp_path / "map" / "manifest.json").read_text())["arrays"]
    assert hashes == reference[0]
    stats = json.loads((tmp_path / "map" / "manifest.json").read_text())["metadata"]["build"]["stats"]
    assert stats["tasks_features_reused"] == NUM_IMAGES and stats["tasks_match_reused"] == 0


def test_task_graph_gives_the_recorded_build(few_images, monkeypatch):
    """The graph, with triangulation in chunks of 100 tracks here, against a build recorded before
    issue 27 item 6 (``recorded_builds.json``: every array's sha256 in the manifest, and the stats;
    the one-process builder this replaced gave those very arrays): the same points, descriptors and
    FREAK, bit for bit. The record holds for its OpenCV and numpy (SIFT's keypoints are theirs); SIFT's
    descriptors also follow the CPU (OpenCV dispatches their code to AVX512_SKX where it can): on a CPU
    without it, those arrays are checked against their own record and every other array against the first."""
    import cv2

    import hierloc.build.graph
    from hierloc.config import load_profile

    record = json.loads((REPO / "tests" / "build" / "recorded_builds.json").read_text())
    recorded, versions = record["templering_first_5_freak"], record["recorded_with"]
    if (cv2.__version__, np.__version__) != (versions["opencv"], versions["numpy"]):
        pytest.skip(f"recorded with OpenCV {versions['opencv']} and numpy {versions['numpy']}: record it again for these")
    monkeypatch.setattr(hierloc.build.graph, "TRACKS_PER_CHUNK", 100)
    profile = load_profile("default").replace(build={"freak": True})  # an evaluation map: FREAK too
    built, stats = build_map(few_images, profile, progress=False, workers=1, retrieval=False)
    assert stats["tasks_triangulate"] > 5 and built.has("points_freak")
    assert built.keyframe_names == recorded["keyframes"]
    with tempfile.TemporaryDirectory() as folder:
        hashes = {name: entry["sha256"] for name, entry in array_hashes(built, Path(folder) / "map").items()}
    expected = dict(recorded["arrays"])
    if not _dispatches_avx512_skx(cv2.getCPUFeaturesLine()):
        expected.update(recorded["descriptors_without_avx512_skx"]["arrays"])
    assert set(expected) - set(recorded["arrays"]) == set()  # the second record replaces, never adds
    assert hashes == expected
    assert {key: stats[key] for key in recorded["stats"]} == recorded["stats"]


def _dispatches_avx512_skx(features_line: str) -> bool:
    """OpenCV's CPU features line: ``*`` marks a dispatched (not baseline) feature, a trailing ``?`` one this CPU lacks."""
    return "AVX512-SKX" in (token.lstrip("*") for token in features_line.split())


def test_the_cpu_features_line_says_whether_sift_runs_avx512():
    assert _dispatches_avx512_skx("SSE SSE2 SSE3 *SSE4.1 *AVX2 *AVX512-SKX *AVX512-CLX?")
    assert not _dispatches_avx512_skx("SSE SSE2 SSE3 *SSE4.1 *AVX2 *AVX_VNNI? *AVX512-SKX? *AVX512-CLX?")  # this AMD EPYC's
    assert _dispatches_avx512_skx("SSE SSE2 SSE3 AVX2 AVX512-SKX")  # a baseline build
    assert not _dispatches_avx512_skx("")


def test_build_map_takes_keyframes_not_tuples(few_images):
    kf = few_images[0]
    with pytest.raises(TypeError, match="build_map: expected hierloc.map.Keyframe items, got tuple"):
        build_map([(kf.name, kf.path, kf.camera, kf.world_from_camera)], progress=False, retrieval=False)


def test_build_stores_each_keyframes_thumbnail(few_images):
    """issue 32: the features task computes the keyframe's 32x24 thumbnail beside its global
    descriptor; the map keeps both, each with its PCA."""
    from hierloc.images import read_image, to_grayscale
    from hierloc.localize.thumbnail import thumbnail_descriptor

    built, _ = build_map(few_images[:4], progress=False, workers=1)
    expected = np.stack([thumbnail_descriptor(to_grayscale(read_image(kf.path))) for kf in few_images[:4]])
    np.testing.assert_allclose(built.keyframe_thumbnail, expected, atol=1e-6)
    assert built.keyframe_thumbnail_pca.shape[0] == 4 and built.metadata["thumbnail_descriptor"]["dim"] == 768
