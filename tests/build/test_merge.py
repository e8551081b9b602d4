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
    images = sorted(load_dataset(root)[0], key=lambda image: image[0])
    T = _b_from_world()
    profile = load_profile("default")
    a, _ = build_map(images[0::2], profile, progress=False, retrieval=False)
    b, _ = build_map([(n, p, c, _carry(T, W)) for n, p, c, W in images[1::2]], profile, progress=False, retrieval=False, units="arbitrary")
    folder = tmp_path_factory.mktemp("halves")
    a.save(folder / "a")
    b.save(folder / "b")
    return root, {n: W for n, _, _, W in images}, folder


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
    errors = [pose_error(merged.keyframe_world_from_camera[k], truth[merged.keyframe_names[k]]) for k in range(merged.num_keyframes)]
    assert max(e[0] for e in errors) < 0.01 and max(e[1] for e in errors) < 1.0  # the full map's poses, within 1 cm / 1 deg
    # same points merged: fewer points than both maps', each merged B point's observations on an A point
    merges = merged.metadata["merges"][-1]["points_merged"]
    assert merges > 100 and merged.num_points == a.num_points + b.num_points - merges
    for name in ("points_xyz", "points_descriptor", "keyframe_world_from_camera"):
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
