"""hierloc map merge (issue 29): two halves of templering, B in a frame of its own (scaled, turned,
moved, arbitrary units), merged into A's frame."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # two small builds and 11 localizations (~20 s)

SCALE = 2.5


def _b_from_world() -> np.ndarray:
    c, s = np.cos(0.7), np.sin(0.7)
    T = np.eye(4)
    T[:3, :3] = SCALE * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [1.0, -2.0, 0.5]
    return T


def _carry(T: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    out = world_from_camera.copy()
    out[:3, :3] = T[:3, :3] / SCALE @ world_from_camera[:3, :3]
    out[:3, 3] = T[:3, :3] @ world_from_camera[:3, 3] + T[:3, 3]
    return out


@pytest.fixture(scope="module")
def halves(dataset, tmp_path_factory):
    from hierloc.build.builder import build_map
    from hierloc.config import load_profile
    from hierloc.formats.dataset import load_dataset

    root = dataset("templering")
    images = sorted(load_dataset(root)[0], key=lambda kf: kf.name)
    T = _b_from_world()
    profile = load_profile("default")
    a, _ = build_map(images[0::2], profile, progress=False, retrieval=False)
    b, _ = build_map(
        [kf.moved(_carry(T, kf.world_from_camera)) for kf in images[1::2]], profile, progress=False, retrieval=False, units="arbitrary"
    )
    folder = tmp_path_factory.mktemp("halves")
    a.save(folder / "a")
    b.save(folder / "b")
    return root, {kf.name: kf.world_from_camera for kf in images}, folder


def test_merge_of_two_halves_puts_b_where_the_full_map_has_it(halves, run_hierloc):
    from hierloc.geometry import pose_error
    from hierloc.map import Map

    root, truth, folder = halves
    args = ["map", "merge", folder / "a", folder / "b", "--images", root / "images", "--out", folder / "c", "--prior", "all"]
    status, out, err = run_hierloc(*args)
    assert status == 0, err
    a, b, merged = (Map.load(folder / name) for name in ("a", "b", "c"))
    assert merged.num_keyframes == a.num_keyframes + b.num_keyframes and merged.units == a.units
    fit = merged.metadata["merges"][-1]["fit"]
    assert fit["kind"] == "similarity" and fit["scale"] == pytest.approx(1 / SCALE, rel=0.01)
    assert fit["inliers"] >= 8 and fit["median_residual"] < 0.01
    errors = {name: pose_error(merged.keyframe_world_from_camera[k], truth[name]) for k, name in enumerate(merged.keyframe_names)}
    # B keyframes whose carried pose misses the A points they matched by more than 2 px take the pose
    # localized in A (its error, not the fit's: up to 2 cm here); the others keep B's, within 1 cm / 1 deg.
    # templeR0040's recorded pose is rolled 180 deg from what its image shows (the A points it matches
    # reproject ~360 px off with it, 0.3 px with the pose localized in A): it is re-posed, its rotation
    # is not the record's
    reposed = set(merged.metadata["merges"][-1]["keyframes_reposed"])
    assert "templeR0040.png" in reposed and len(reposed) < b.num_keyframes
    assert max(e[0] for e in errors.values()) < 0.02 and max(e[0] for n, e in errors.items() if n not in reposed) < 0.01
    assert max(e[1] for name, e in errors.items() if name != "templeR0040.png") < 2.0
    assert max(e[1] for name, e in errors.items() if name not in reposed) < 1.0
    # same points merged: fewer points than both maps', each merged B point's observations on an A point
    # B's points triangulated again with the poses kept: those without two observations within
    # build.max_reprojection_px of them are dropped (few: 72 of 965 here, by the re-posed keyframes)
    record = merged.metadata["merges"][-1]
    merges, dropped = record["points_merged"], record["points_dropped"]
    assert merges > 100 and dropped < 0.15 * b.num_points and merged.num_points == a.num_points + b.num_points - merges - dropped
    assert np.array_equal(merged.match_words, a.match_words) and len(merged.points_word) == merged.num_points  # A's words
    for name in ("points_xyz", "points_descriptor", "keyframe_world_from_camera", "points_word"):
        assert np.array_equal(np.asarray(merged.arrays[name])[: len(a.arrays[name])], np.asarray(a.arrays[name])), name
    shared = merged.point_obs_keyframe[merged.point_obs_indptr[0] : merged.point_obs_indptr[a.num_points]]
    assert (shared >= a.num_keyframes).sum() > 100  # A's points seen by B's keyframes now


def test_merge_is_refused_when_the_overlap_is_too_small(halves, run_hierloc):
    root, _, folder = halves
    args = ["map", "merge", folder / "a", folder / "b", "--images", root / "images", "--out", folder / "d", "--prior", "all"]
    status, _, err = run_hierloc(*args, "--min-keyframes", "20")
    assert status != 0 and "too small to trust" in err and not (folder / "d").exists()
    status, _, err = run_hierloc(*args[:-2], "--out", folder / "a")
    assert status != 0 and "input map" in err
    # no keyframe within --max-error of one transform: refused, with the residual a fit to all of them leaves
    status, _, err = run_hierloc(*args, "--max-error", "1e-9")
    assert status != 0 and "agree on one transform within 1e-09 metres" in err and "median residual of" in err
    assert not (folder / "d").exists()
    (folder / "no-images").mkdir(exist_ok=True)  # B's images not where --images says
    status, _, err = run_hierloc(*args[:4], "--images", folder / "no-images", *args[6:])
    assert status != 0 and "holds none of the 11 keyframe images" in err and not (folder / "d").exists()


def test_a_carried_pose_stands_only_where_it_explains_the_matches_as_the_localized_one_does():
    from hierloc.build.merge import CARRIED_MAX_RATIO, carried_pose_stands

    assert carried_pose_stands(0.6, 0.4, 2.0)  # an exact B: about the localized pose's own error
    assert carried_pose_stands(0.0, 0.0, 2.0)
    assert not carried_pose_stands(2.5, 2.0, 2.0)  # over build.max_reprojection_px
    # kitti07's --sfm half: under the bar, but 17-44 cm off along the optical axis
    assert not carried_pose_stands(1.98, 0.52, 2.0)
    assert carried_pose_stands(CARRIED_MAX_RATIO * 0.5, 0.5, 2.0) and not carried_pose_stands(CARRIED_MAX_RATIO * 0.5 + 1e-9, 0.5, 2.0)


def test_a_bent_half_takes_its_poses_from_a_and_its_points_again(halves, monkeypatch):
    """B in arbitrary units and bent as an SfM map drifts (every other keyframe turned 3 deg about its
    own centre, B's points left as they were): no similarity fits those keyframes (80 px at templering's
    focal length), so they take the poses localized in A, and B's points are triangulated again with them;
    the merged keyframes are the full map's within the localizer's error (2 cm / 2 deg here; the
    carried poses of the bent ones were 3 deg off, 80 px)."""
    import cv2

    from hierloc.build.merge import merge_maps
    from hierloc.config import load_profile
    from hierloc.geometry import pose_error
    from hierloc.map import Map

    root, truth, folder = halves
    a, b = Map.load(folder / "a"), Map.load(folder / "b")
    poses = np.array(b.keyframe_world_from_camera)
    turn = cv2.Rodrigues(np.array([np.radians(3.0), 0.0, 0.0]))[0]
    bent = [b.keyframe_names[k] for k in range(1, b.num_keyframes, 2)]
    poses[1::2, :3, :3] = poses[1::2, :3, :3] @ turn
    b.arrays["keyframe_world_from_camera"] = poses
    profile = load_profile("default").replace(localizer={"prior": "all"})
    import hierloc.build.update as update

    localized, localize_session = {}, update.localize_session

    def recorded(*args, **kwargs):  # the localizations merge_maps makes, kept to compare
        outcomes = localize_session(*args, **kwargs)
        localized.update({o.name: o.world_from_camera for o in outcomes if o.success})
        return outcomes

    monkeypatch.setattr(update, "localize_session", recorded)
    merged, report = merge_maps(a, b, root / "images", profile, progress=False)
    assert set(bent) <= set(report["keyframes_reposed"])
    # a re-posed keyframe takes the localizer's pose as it is (no second refinement on its 12 px inliers)
    for name in report["keyframes_reposed"]:
        assert np.array_equal(merged.keyframe_world_from_camera[merged.keyframe_names.index(name)], localized[name]), name
    errors = {name: pose_error(merged.keyframe_world_from_camera[k], truth[name]) for k, name in enumerate(merged.keyframe_names)}
    assert max(e[0] for e in errors.values()) < 0.02  # the localizer's own error (see the test above)
    assert max(e[1] for name, e in errors.items() if name != "templeR0040.png") < 2.0
    # the localized poses are 1-7 px off at templering's focal length (1520 px): B's observations from
    # them beyond build.max_reprojection_px go, and about half of B's points with them (kitti07: 8 %)
    assert report["points_retriangulated"] > 0.4 * b.num_points and report["points_merged"] > 100
    assert merged.num_points == a.num_points + b.num_points - report["points_merged"] - report["points_dropped"]
