"""map update --adjust (issue 29): a bundle adjustment of what the update added, the map held fixed."""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest

from hierloc.geometry import Camera, invert_pose

CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
OLD, NEW = 4, 2  # keyframes
OLD_POINTS, NEW_POINTS = 150, 50


def _scene(seed: int = 0, cameras=(CAMERA,)):
    """(map, true poses, true points): keyframes 0.1 m apart along x looking down z, points 4-8 m away;
    the old keyframes see the old points, the last old one and the new ones see the new points too
    (0.3 px noise), the last new one not the first 50 old points. The new keyframes' poses are a few cm
    off, the new points 2 cm off, as an update hands them over; the old ones are exact."""
    from hierloc.map import Map

    rng = np.random.default_rng(seed)
    truth = np.stack([np.eye(4) for _ in range(OLD + NEW)])
    truth[:, 0, 3] = 0.1 * np.arange(OLD + NEW)
    points = rng.uniform([-2, -1.5, 4], [2, 1.5, 8], (OLD_POINTS + NEW_POINTS, 3))
    obs_keyframe, obs_point, obs_xy = [], [], []
    for k in range(OLD + NEW):
        seen = np.arange(OLD_POINTS + NEW_POINTS) if k >= OLD - 1 else np.arange(OLD_POINTS)
        if k == OLD + 1:  # old points only one new keyframe sees (one observation of them in the problem)
            seen = seen[50:]
        camera_from_world = invert_pose(truth[k])
        local = points[seen] @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
        uv = local[:, :2] / local[:, 2:] @ CAMERA.K[:2, :2].T + CAMERA.K[:2, 2]
        obs_keyframe += [k] * len(seen)
        obs_point += seen.tolist()
        obs_xy.append(uv + rng.normal(0, 0.3, uv.shape))
    given = truth.copy()
    given[OLD, :3, 3] += [0.03, -0.02, 0.01]
    given[OLD + 1, :3, 3] += [-0.02, 0.03, 0.02]
    given[OLD + 1, :3, :3] = cv2.Rodrigues(np.radians([0.3, -0.2, 0.1]))[0]
    xyz = points.copy()
    xyz[OLD_POINTS:] += rng.normal(0, 0.02, (NEW_POINTS, 3))
    built = Map.from_observations(
        keyframe_names=[f"k{k}.png" for k in range(OLD + NEW)],
        cameras=list(cameras),
        keyframe_camera=np.full(OLD + NEW, list(cameras).index(CAMERA), np.int32),
        keyframe_world_from_camera=given,
        points_xyz=xyz,
        points_descriptor=rng.integers(0, 256, (len(xyz), 128), dtype=np.uint8),
        obs_keyframe=np.array(obs_keyframe),
        obs_point=np.array(obs_point),
        obs_xy=np.concatenate(obs_xy),
        obs_descriptor=rng.integers(0, 256, (len(obs_point), 128), dtype=np.uint8),
    )
    return built, truth, points


def _build_config():
    from hierloc.config import load_profile

    return load_profile("default").build


def test_adjustment_brings_perturbed_new_keyframes_back_and_keeps_the_old_arrays():
    pytest.importorskip("pycolmap")
    from hierloc.build.adjust import adjust_added
    from hierloc.build.triangulation import max_triangulation_angle
    from hierloc.geometry import pose_error

    before, truth, points = _scene()
    config = _build_config()
    after, record = adjust_added(before, OLD, OLD_POINTS, config)
    for k in range(OLD, OLD + NEW):
        assert pose_error(before.keyframe_world_from_camera[k], truth[k])[0] > 0.03  # a few cm off before
        position, rotation = pose_error(after.keyframe_world_from_camera[k], truth[k])
        assert position < 0.004 and rotation < 0.05, (k, position, rotation)
    # the map's frame: old poses, points, descriptors and observations bit-identical
    for name in ("keyframe_world_from_camera", "keyframe_camera"):
        assert np.array_equal(np.asarray(after.arrays[name])[:OLD], np.asarray(before.arrays[name])[:OLD]), name
    for name in ("points_xyz", "points_descriptor"):
        assert np.array_equal(np.asarray(after.arrays[name])[:OLD_POINTS], np.asarray(before.arrays[name])[:OLD_POINTS]), name
    old_rows = int(before.keyframe_obs_indptr[OLD - 1])  # keyframes 0..2 saw nothing new
    for name in ("keyframe_obs_point", "keyframe_obs_xy", "keyframe_obs_descriptor"):
        assert np.array_equal(np.asarray(after.arrays[name])[:old_rows], np.asarray(before.arrays[name])[:old_rows]), name
    # the new points moved toward the truth; those kept pass the triangulation's angle rule
    kept = after.num_points - OLD_POINTS
    assert record["points_dropped"] == NEW_POINTS - kept and kept >= NEW_POINTS // 2
    assert (np.diff(np.asarray(after.point_obs_indptr))[OLD_POINTS:] >= 2).all()
    obs_point = np.repeat(np.arange(after.num_points), np.diff(np.asarray(after.point_obs_indptr)))
    angles = max_triangulation_angle(
        np.asarray(after.points_xyz),
        obs_point,
        np.asarray(after.point_obs_keyframe),
        np.asarray(after.keyframe_world_from_camera)[:, :3, 3],
        after.num_points,
    )
    assert (angles[OLD_POINTS:] >= config.min_triangulation_angle_deg).all()
    # the record of the session's manifest
    assert record["adjusted"] and record["constant_points"] == OLD_POINTS
    assert record["anchor_observations"] == 50 and record["constant_keyframes"] == 2  # keyframe 3, and 0 for the anchors
    assert record["final_cost"] < record["initial_cost"] and record["iterations"] >= 1
    assert record["rms_before_px"] > 1.0 and record["rms_after_px"] < 0.6  # 0.3 px noise per axis
    json.dumps(record)


def test_a_camera_no_keyframe_uses_keeps_its_place():
    """The checks drop observations (a new map is assembled): the map's camera list and every
    keyframe's camera index stay as they were, an unused camera first included."""
    pytest.importorskip("pycolmap")
    from hierloc.build.adjust import adjust_added

    unused = Camera("PINHOLE", 320, 240, (250.0, 250.0, 160.0, 120.0))
    before, _, _ = _scene(cameras=(unused, CAMERA))
    after, record = adjust_added(before, OLD, OLD_POINTS, _build_config())
    assert record["observations_dropped"] > 0
    assert after.cameras == before.cameras and np.array_equal(after.keyframe_camera, before.keyframe_camera)


def test_an_empty_update_is_a_no_op():
    from hierloc.build.adjust import adjust_added

    built, _, _ = _scene()
    same, record = adjust_added(built, built.num_keyframes, built.num_points, _build_config())
    assert same is built and record["adjusted"] is False and record["reason"] == "nothing added"


def test_adjust_session_gives_the_added_frames_their_adjusted_poses():
    pytest.importorskip("pycolmap")
    from hierloc.build.adjust import adjust_session
    from hierloc.build.update import FrameOutcome

    grown, _, _ = _scene()
    base = type("Base", (), {"num_keyframes": OLD, "num_points": OLD_POINTS})()
    outcomes = [FrameOutcome(k, f"k{k}.png", None, float(k), world_from_camera=np.eye(4)) for k in range(OLD, OLD + NEW)]
    stats: dict = {}
    adjusted, record = adjust_session(grown, base, outcomes, _build_config(), stats)
    for k, o in zip(range(OLD, OLD + NEW), outcomes):
        assert np.array_equal(o.world_from_camera, adjusted.keyframe_world_from_camera[k])
    assert stats["adjust_s"] >= 0 and record["keyframes"] == NEW


def test_adjust_without_pycolmap_is_refused_in_one_line(monkeypatch, tmp_path, run_hierloc):
    from helpers import small_map, write_png

    from hierloc.build.adjust import ADJUST_EXTRA, adjust_added

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap: ImportError
    built, _, _ = _scene()
    with pytest.raises(ValueError, match=r"\[sfm\] extra"):
        adjust_added(built, OLD, OLD_POINTS, _build_config())
    small_map(freak=False).save(tmp_path / "map")
    (tmp_path / "images").mkdir()
    write_png(tmp_path / "images" / "a.png")
    args = ["map", "update", tmp_path / "map", "--images", tmp_path / "images", "--camera", "PINHOLE 64 48 50 50 32 24"]
    status, out, err = run_hierloc(*args, "--out", tmp_path / "new", "--adjust", "rounds")
    assert status != 0 and ADJUST_EXTRA in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "new").exists()


def test_update_map_refuses_an_unknown_adjust_mode():
    from helpers import small_map

    from hierloc.build.update import update_map

    with pytest.raises(ValueError, match="adjust must be off, rounds or end"):
        update_map(small_map(freak=False), [("a.png", "a.png")], CAMERA, None, "test", adjust="yes")


@pytest.mark.parametrize("mode", ["rounds", "end"])
def test_update_with_adjust_on_templering_keeps_the_map_and_records_the_adjustment(mode, dataset, templering_map, tmp_path, run_hierloc):
    """templering's map updated with 4 of its queries (poses withheld), --adjust: the added keyframes
    within millimetres of their true poses, every old array as it was, the manifest's rounds carry the
    adjustment (its robust cost down; the rms of the observations kept not above the rms before)."""
    pytest.importorskip("pycolmap")
    from hierloc.formats.queries import load_queries_gt
    from hierloc.geometry import pose_error
    from hierloc.map import Map

    root = dataset("templering")
    names = [line.split()[0] for line in (root / "queries_with_intrinsics.txt").read_text().splitlines() if line.strip()][2:6]
    (tmp_path / "session").mkdir()
    for name in names:
        (tmp_path / "session" / name).symlink_to(root / "images" / name)
    camera = "PINHOLE 640 480 1520.4 1525.9 302.82 247.37"
    args = ["-q", "map", "update", templering_map, "--images", tmp_path / "session", "--camera", camera, "--out", tmp_path / "new"]
    status, out, err = run_hierloc(*args, "--adjust", mode, "--prior", "all", "--no-stream", "--workers", "1", "--executor", "local")
    assert status == 0, err
    before, after = Map.load(templering_map), Map.load(tmp_path / "new")
    truth = load_queries_gt(root / "queries_gt.txt")
    K, P = before.num_keyframes, before.num_points
    errors = [pose_error(after.keyframe_world_from_camera[k], truth[after.keyframe_names[k]])[0] for k in range(K, after.num_keyframes)]
    assert len(errors) == len(names) and np.median(errors) < 0.002 and max(errors) < 0.01
    for name in ("keyframe_camera", "keyframe_world_from_camera", "points_xyz", "points_descriptor"):
        assert np.array_equal(np.asarray(before.arrays[name]), np.asarray(after.arrays[name])[: len(before.arrays[name])]), name
    assert np.array_equal(after.keyframe_obs_indptr[: K + 1], before.keyframe_obs_indptr)  # no map images: old rows as they were
    assert after.num_points > P
    session = json.loads((tmp_path / "new" / "manifest.json").read_text())["metadata"]["sessions"][-1]
    records = [r["adjust"] for r in session["rounds"] if "adjust" in r]
    assert records and session["stats"]["adjusted"] == mode and all(r["adjusted"] for r in records)
    if mode == "end":
        assert len(records) == 1 and records[0]["keyframes"] == len(names)
    assert all(r["final_cost"] <= r["initial_cost"] and r["rms_kept_px"] <= r["rms_before_px"] for r in records)
    assert "adjusted: reprojection rms" in out
