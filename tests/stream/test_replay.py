"""Replay (JSON lines, resume, report) on the synthetic room, and the localizer on real data."""

import json
import os

import cv2
import numpy as np
import pytest
from helpers import CAMERA, write_png

from hierloc.cli.main import main as hierloc_main
from hierloc.config import load_profile
from hierloc.geometry import Camera, invert_pose, pose_to_qt
from hierloc.images import read_image
from hierloc.map import Map
from hierloc.metrics import THRESHOLDS_M, accuracy, build_report, threshold_key
from hierloc.stream.replay import query_path, replay
from hierloc.stream.sequence import read_done

REPORT_KEYS = {
    "queries",
    "localized",
    "recall",
    "recall_pose",
    "precision",
    "median_position_error_m",
    "median_rotation_error_deg",
    "common_offset",
    "timing_ms",
    "budget_ms",
    "over_budget_fraction",
    "settings_over_time",
}
STAGES = {"network", "global_search", "features", "clustering", "matching", "pnp", "total"}


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, build_synthetic_map):
    """The synthetic room as a dataset folder: map/, images/, query list, ground truth."""
    map, queries = build_synthetic_map(num_map_frames=16, num_query_frames=4)
    root = tmp_path_factory.mktemp("synthetic")
    map.save(root / "map")
    (root / "images").mkdir()
    lines, gt_lines = [], []
    for j, (image, camera, world_from_camera) in enumerate(queries):
        name = f"q{j}.png"
        cv2.imwrite(str(root / "images" / name), image)
        lines.append(f"{name} {camera.to_string()}")
        qvec, tvec = pose_to_qt(invert_pose(world_from_camera))
        gt_lines.append(" ".join([name, *map_str(qvec), *map_str(tvec)]))
    (root / "queries_with_intrinsics.txt").write_text("\n".join(lines) + "\n")
    (root / "queries_gt.txt").write_text("# name qw qx qy qz tx ty tz\n" + "\n".join(gt_lines) + "\n")
    return root, queries[0][1]


def map_str(values):
    return [repr(float(v)) for v in values]


def test_metrics_definitions():
    recall, precision = accuracy([0.005, 0.2, 3.0], num_queries=4)
    assert list(recall) == ["0.01m", "0.05m", "0.1m", "0.25m", "0.5m", "1.0m"]
    assert recall["0.01m"] == 0.25 and precision["0.01m"] == pytest.approx(1 / 3)
    assert recall["0.25m"] == 0.5 and precision["1.0m"] == pytest.approx(2 / 3)
    assert [threshold_key(t) for t in THRESHOLDS_M] == list(recall)
    empty = build_report([], with_ground_truth=True)
    assert empty["queries"] == 0 and empty["median_position_error_m"] is None
    assert set(build_report([], with_ground_truth=False)) == {"queries", "localized", "timing_ms"}


def test_replay_writes_lines_and_report(dataset_dir, tmp_path):
    root, _ = dataset_dir
    out, report_path = tmp_path / "poses.jsonl", tmp_path / "report.json"
    report = replay(
        root / "map",
        root / "images",
        out,
        queries=root / "queries_with_intrinsics.txt",
        gt=root / "queries_gt.txt",
        prior="oracle",
        report_path=report_path,
        progress=False,
    )
    assert json.loads(report_path.read_text()) == report
    assert set(report) == REPORT_KEYS
    assert set(report["timing_ms"]) == STAGES and set(report["timing_ms"]["total"]) == {"p50", "p95"}
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["name"] for r in records] == [f"q{j}.png" for j in range(4)]
    assert report["queries"] == 4 and report["localized"] == sum(r["success"] for r in records) >= 3
    errors = [r["position_error_m"] for r in records if r["success"]]
    assert report["recall"]["0.1m"] == sum(e <= 0.1 for e in errors) / 4
    assert report["median_position_error_m"] == pytest.approx(np.median(errors))
    assert report["median_position_error_m"] < 0.05
    # the service's schema-1 record, plus the truth
    from hierloc.formats.poses import KEYS

    good = next(r for r in records if r["success"])
    assert set(KEYS) <= set(good) and good["schema"] == 1 and [r["frame"] for r in records] == [0, 1, 2, 3]
    assert len(good["quaternion_wxyz"]) == 4 and good["setting"]["num_prior_frames"] == 10 and good["inliers"] > 0
    np.testing.assert_allclose(good["translation"], np.array(good["world_from_camera"])[:3, 3])
    assert good["covariance"] is not None and len(good["covariance"]) == 6
    assert np.array(good["truth"]).shape == (4, 4) and good["position_error_m"] < 0.05


def test_resume_after_a_torn_line_and_no_gt(dataset_dir, tmp_path):
    root, camera = dataset_dir
    out = tmp_path / "poses.jsonl"
    replay(root / "map", root / "images", out, queries=root / "queries_with_intrinsics.txt", prior="all", progress=False)
    lines = out.read_text().splitlines()
    # A crash while writing the third line: two complete lines and half of one.
    out.write_text("\n".join(lines[:2]) + "\n" + lines[2][: len(lines[2]) // 2])
    assert len(read_done(out)) == 2
    report = replay(
        root / "map", root / "images", out, queries=root / "queries_with_intrinsics.txt", prior="all", resume=True, progress=False
    )
    again = out.read_text().splitlines()
    assert again[:2] == lines[:2] and len(again) == 4
    assert [json.loads(line)["name"] for line in again] == [f"q{j}.png" for j in range(4)]
    # no GT: no accuracy keys; no governor: budget_ms and over_budget_fraction are None
    assert set(report) == {"queries", "localized", "timing_ms", "budget_ms", "over_budget_fraction", "settings_over_time"}
    assert report["budget_ms"] is None and report["over_budget_fraction"] is None
    assert "position_error_m" not in json.loads(again[3])


def test_cli_plain_folder_with_camera(dataset_dir, tmp_path, run_hierloc):
    root, camera = dataset_dir
    out, report = tmp_path / "poses.jsonl", tmp_path / "report.json"
    where = ("--map", root / "map", "--images", root / "images", "--out", out, "--report", report)
    status, stdout, _ = run_hierloc("replay", *where, "--camera", camera.to_string(), "--prior", "all")
    assert status == 0
    assert json.loads(report.read_text())["queries"] == 4
    assert json.loads(stdout.strip().splitlines()[-1])["queries"] == 4


def test_bad_input_is_a_clear_error(dataset_dir, tmp_path, run_hierloc):
    root, camera = dataset_dir
    queries = root / "queries_with_intrinsics.txt"

    def replay_with(*args, map=root / "map"):
        return run_hierloc("replay", "--map", map, "--images", root / "images", "--out", tmp_path / "p.jsonl", *args)

    status, _, err = replay_with("--prior", "oracle", "--queries", queries)
    assert status == 2 and "ground truth" in err
    status, _, err = replay_with("--queries", queries, "--prior", "all", map=tmp_path / "nowhere")
    assert status == 2 and "nowhere" in err
    # --camera would be silently ignored beside --queries (a camera per query): the pair is refused
    status, _, err = replay_with("--queries", queries, "--camera", camera.to_string(), "--prior", "all")
    assert status == 2 and "--queries" in err and "--camera" in err and "not both" in err
    assert not (tmp_path / "p.jsonl").exists()


# --- real data ---------------------------------------------------------------------------------
def _build(dataset, name):
    from hierloc.build.builder import build_map_from_colmap

    root = dataset(name)
    built, _ = build_map_from_colmap(root / "map", root / "images", load_profile("default"), progress=False, retrieval=False)
    return root, built


@pytest.fixture(scope="module")
def templering(dataset, templering_map):

    return dataset("templering"), Map.load(templering_map)


@pytest.fixture(scope="module")
def herzjesu(dataset):
    return _build(dataset, "herzjesu")


@pytest.mark.slow
@pytest.mark.data
def test_templering_oracle_within_5mm(templering, tmp_path):
    root, built = templering
    # The default profile: N=10 oracle prior frames, 4 px RANSAC threshold (22/24 measured).
    report = replay(
        built,
        root / "images",
        tmp_path / "p.jsonl",
        queries=root / "queries_with_intrinsics.txt",
        gt=root / "queries_gt.txt",
        prior="oracle",
        profile=load_profile("default"),
        progress=False,
    )
    records = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert len(records) == 24
    within = sum(1 for r in records if r["success"] and r["position_error_m"] <= 0.005)
    assert within >= 20, within
    # templeR0041's ground-truth rotation is off by 180 degrees (shared/data/README.md): its
    # position is right, so position-only recall counts it and recall on the full pose does not.
    bad = next(r for r in records if r["name"].endswith("templeR0041.png"))
    if bad["success"] and bad["position_error_m"] <= 0.01:
        assert bad["rotation_error_deg"] > 170
        assert report["recall_pose"]["0.01m,1.0deg"] <= report["recall"]["0.01m"] - 1 / 24


@pytest.mark.slow
@pytest.mark.data
def test_herzjesu_oracle_within_5cm(herzjesu, tmp_path):
    root, built = herzjesu
    report = replay(
        built,
        root / "images",
        tmp_path / "p.jsonl",
        queries=root / "queries_with_intrinsics.txt",
        gt=root / "queries_gt.txt",
        prior="oracle",
        progress=False,
    )
    assert report["queries"] == 8
    assert report["recall"]["0.05m"] == 1.0, report["recall"]


@pytest.mark.slow
@pytest.mark.data
def test_other_scene_is_not_localized(herzjesu, dataset):
    """Precision: another scene's queries (fountain-P11 images, another facade) against the
    herzjesu map, with every keyframe as prior and with ten random keyframes: at most 10 % may
    come back localized. (The stairs sample, meant for this, has no colour images.)"""
    from hierloc.formats.colmap import read_model
    from hierloc.localize.localizer import Localizer

    _, built = herzjesu
    fountain = dataset("fountain")
    camera = next(iter(read_model(fountain / "map").cameras.values()))
    images = sorted((fountain / "images").rglob("*.jpg"))[::2]
    localizer = Localizer(built, load_profile("default").replace(localizer={"prior": "all"}))
    rng = np.random.default_rng(0)
    localized = {"all": 0, "random": 0}
    for path in images:
        image = read_image(path)
        localized["all"] += localizer.localize(image, camera).success
        random_prior = rng.choice(built.num_keyframes, 10, replace=False)
        localized["random"] += localizer.localize(image, camera, prior_frames=random_prior).success
    assert len(images) >= 10
    assert max(localized.values()) <= 0.1 * len(images), localized


@pytest.mark.slow
@pytest.mark.data
def test_virtual_gallery_kapture_queries(dataset, tmp_path):
    """A kapture query folder serves as query list and ground truth (rig cameras composed)."""
    from hierloc.build.builder import build_map
    from hierloc.formats.kapture import read_kapture

    root = dataset("virtual_gallery")
    built, _ = build_map(read_kapture(root / "mapping"), load_profile("default"), progress=False, retrieval=False)
    report = replay(
        built,
        root / "query" / "sensors" / "records_data",
        tmp_path / "p.jsonl",
        queries=root / "query",
        gt=root / "query",
        prior="oracle",
        progress=False,
    )
    assert report["queries"] == 4
    assert report["recall"]["0.05m"] == 1.0, report


# --- replay: bad queries are recorded and the run goes on; names stay inside --images -------
def test_replay_records_bad_images_and_goes_on(saved, tmp_path, capsys):
    _, path = saved
    images = tmp_path / "images"
    images.mkdir()
    write_png(images / "a_good.png")
    (images / "b_empty.png").write_bytes(b"")
    (images / "c_corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    write_png(os.path.join(os.fsencode(images), b"d_x\xff.png"))
    out, report = tmp_path / "poses.jsonl", tmp_path / "report.json"
    args = [
        "replay",
        "--map",
        str(path),
        "--images",
        str(images),
        "--camera",
        CAMERA,
        "--prior",
        "all",
        "--out",
        str(out),
        "--report",
        str(report),
    ]
    assert hierloc_main(args) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["name"][:2] for r in records] == ["a_", "b_", "c_", "d_"]
    reasons = {r["name"][:2]: r["reason"] for r in records}
    assert "b_empty.png: cannot read image (empty file)" in reasons["b_"]
    assert "c_corrupt.png: cannot read image" in reasons["c_"]
    assert not reasons["d_"].startswith("bad input")  # the non-UTF-8 name was read and localized
    assert records[3]["num_keypoints"] > 0
    assert json.loads(report.read_text())["queries"] == 4 and not records[1]["success"]
    (images / "b_empty.png").unlink()
    write_png(images / "e_new.png")
    assert hierloc_main([*args, "--resume"]) == 0  # resume goes past the bad ones too
    assert len(out.read_text().splitlines()) == 5


def test_replay_refuses_query_names_outside_images(saved, tmp_path):
    _, path = saved
    images = tmp_path / "images"
    images.mkdir()
    write_png(images / "q.png")
    write_png(tmp_path / "outside.png")
    (tmp_path / "queries.txt").write_text(
        f"q.png {CAMERA}\n../outside.png {CAMERA}\n{tmp_path / 'outside.png'} {CAMERA}\nmissing.png {CAMERA}\n"
    )
    out = tmp_path / "poses.jsonl"
    assert (
        hierloc_main(
            [
                "replay",
                "--map",
                str(path),
                "--images",
                str(images),
                "--prior",
                "all",
                "--queries",
                str(tmp_path / "queries.txt"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 4 and [r["success"] for r in records[1:]] == [False] * 3
    assert "not a relative path inside --images" in records[1]["reason"]
    assert "not a relative path inside --images" in records[2]["reason"]
    # never read: no localizer diagnosis (schema 1: present when the frame reached the localizer)
    assert "num_keypoints" not in records[1] and "num_keypoints" not in records[2]
    assert "missing.png: cannot read image (file not found)" in records[3]["reason"]
    with pytest.raises(ValueError, match="not a relative path inside --images"):
        query_path(images, "a\0b.png")
    assert query_path(images, "sub/q.png") == images / "sub" / "q.png"


@pytest.mark.data
def test_a_stream_frames_total_counts_the_trackers_own_work(templering, monkeypatch):
    """Issue 31: the tracker's work before the localizer's (its prediction, the tracking prior, the checks)
    and after the pose (the judgement) was outside the frame's total: 0.3-0.8 ms a tracked frame. A
    prediction made to take 300 ms shows in every frame's total, and in the budget's in-frame clock."""
    import time

    from hierloc.localize.localizer import Localizer
    from hierloc.stream.tracking import Tracker

    root, built = templering
    queries = [line.split() for line in (root / "queries_with_intrinsics.txt").read_text().splitlines() if line.strip()][:3]
    localizer = Localizer(built, load_profile("default").replace(localizer={"prior": "all"}))  # a map without descriptors
    tracker = Tracker(localizer)
    predict = Tracker._predict

    def slow_predict(self, stamp):
        time.sleep(0.3)
        return predict(self, stamp)

    monkeypatch.setattr(Tracker, "_predict", slow_predict)
    try:
        for index, (name, *camera) in enumerate(queries):
            started = time.perf_counter()
            result = tracker.localize(root / "images" / name, Camera.from_string(" ".join(camera)), stamp=index * 0.1)
            wall = (time.perf_counter() - started) * 1e3
            assert 300.0 <= result.timings["total"] <= wall
            assert localizer.profiler.frame_ms()["total"] == pytest.approx(result.timings["total"])
    finally:
        tracker.close()
    direct = localizer.localize(root / "images" / queries[0][0], Camera.from_string(" ".join(queries[0][1:])))
    assert direct.timings["total"] < 300.0  # a direct call is its own frame: no tracker's start carried over
