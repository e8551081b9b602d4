"""XFeat through the whole pipeline: map build, the map format, refusals of a mismatched profile,
localization on real data."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.cli import main
from hierloc.config import load_profile
from hierloc.formats.queries import load_dataset_queries, load_queries_gt
from hierloc.geometry import Camera, pose_error
from hierloc.localizer import Localizer
from hierloc.map import Map, MapError, check_map_features, local_descriptor_info
from hierloc.matching import match_descriptors
from hierloc.priors import oracle_prior_frames


def tiny_map(kind: str, descriptors: np.ndarray) -> Map:
    camera = Camera.from_string("PINHOLE 640 480 500 500 320 240")
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = 1.0
    n = len(descriptors)
    return Map.from_observations(
        ["a.png", "b.png"],
        [camera],
        np.zeros(2, np.int32),
        poses,
        np.column_stack([np.arange(n), np.zeros(n), np.full(n, 5.0)]),
        descriptors,
        obs_keyframe=np.repeat([0, 1], n),
        obs_point=np.tile(np.arange(n), 2),
        obs_xy=np.full((2 * n, 2), 100.0),
        metadata={"local_descriptor": local_descriptor_info(kind, "sift" if kind == "sift" else "xfeat:test")},
    )


def unit_rows(rng, n, dim=64):
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_xfeat_map_format_round_trip_and_checks(tmp_path):
    rng = np.random.default_rng(0)
    descriptors = unit_rows(rng, 5)
    built = tiny_map("xfeat", descriptors)
    assert built.points_descriptor.dtype == np.float16 and built.points_descriptor.shape == (5, 64)
    loaded = Map.load(built.save(tmp_path / "m"), verify=True)
    assert loaded.local_descriptor["kind"] == "xfeat"
    assert (loaded.local_descriptor["dim"], loaded.local_descriptor["dtype"]) == (64, "float16")
    np.testing.assert_array_equal(loaded.points_descriptor, descriptors.astype(np.float16))
    # a manifest that claims XFeat over SIFT-shaped descriptors is refused, naming the file
    sift = tiny_map("sift", rng.integers(0, 255, (5, 128)).astype(np.uint8))
    sift.metadata["local_descriptor"] = local_descriptor_info("xfeat", "x")
    with pytest.raises(MapError, match="points_descriptor.npy: dtype is uint8, expected float16"):
        sift.validate(tmp_path / "bad")


def test_profile_and_map_of_other_kinds_are_refused():
    rng = np.random.default_rng(1)
    xfeat_map = tiny_map("xfeat", unit_rows(rng, 5))
    sift_map = tiny_map("sift", rng.integers(0, 255, (5, 128)).astype(np.uint8))
    sift_profile, xfeat_profile = load_profile("default"), load_profile("xfeat")
    with pytest.raises(MapError, match="local descriptors are xfeat .* features.kind is sift.*profiles/xfeat.yaml"):
        Localizer(xfeat_map, sift_profile.replace(localizer={"prior": "oracle"}))
    with pytest.raises(MapError, match="local descriptors are sift .* features.kind is xfeat"):
        Localizer(sift_map, xfeat_profile.replace(localizer={"prior": "oracle"}))
    with pytest.raises(MapError, match="rebuild the map with this model"):
        check_map_features(xfeat_map, xfeat_profile.features, "xfeat:other")
    check_map_features(xfeat_map, xfeat_profile.features, "xfeat:test")  # the same space passes


def test_matching_is_dimension_generic():
    rng = np.random.default_rng(2)
    points = unit_rows(rng, 50)
    queries = points[[3, 7, 11]] + 0.01 * unit_rows(rng, 3)
    q, p, d = match_descriptors(queries.astype(np.float32), points.astype(np.float16), ratio=0.8)
    assert q.tolist() == [0, 1, 2] and p.tolist() == [3, 7, 11]
    expected = np.linalg.norm(queries - points[[3, 7, 11]].astype(np.float16).astype(np.float32), axis=1)
    np.testing.assert_allclose(d, expected, atol=1e-4)
    q, _, _ = match_descriptors(np.zeros((0, 64), np.float32), points.astype(np.float16))
    assert len(q) == 0


@pytest.fixture(scope="module")
def templering_xfeat(dataset, tmp_path_factory):
    root = dataset("templering")
    out = tmp_path_factory.mktemp("maps") / "templering_xfeat"
    assert (
        main(
            [
                "map",
                "build",
                "--colmap",
                str(root / "map"),
                "--images",
                str(root / "images"),
                "--out",
                str(out),
                "--profile",
                "xfeat",
                "--no-retrieval",
            ]
        )
        == 0
    )
    return root, out


@pytest.mark.data
def test_templering_xfeat_map_and_localization(templering_xfeat, capsys, tmp_path):
    """Measured: 3,687 points; 24/24 queries localized with the oracle prior (N=10), 23 within
    1 cm, median 2.6 mm (SIFT: 1.0 cm for 24, median 0.6 mm; XFeat keypoints are whole pixels)."""
    root, path = templering_xfeat
    m = Map.load(path, verify=True)
    assert m.local_descriptor["kind"] == "xfeat" and m.points_descriptor.dtype == np.float16
    assert m.num_points > 2500 and not m.has("points_freak")
    assert m.local_descriptor["descriptor_space"].startswith("xfeat:")
    # the SIFT profile refuses the map, through the CLI, with one clear line
    assert (
        main(
            [
                "replay",
                "--map",
                str(path),
                "--images",
                str(root / "images"),
                "--queries",
                str(root / "queries_with_intrinsics.txt"),
                "--prior",
                "all",
                "--out",
                str(tmp_path / "p.jsonl"),
            ]
        )
        == 2
    )
    assert "features.kind is sift" in capsys.readouterr().err
    profile = load_profile("xfeat").replace(localizer={"prior": "oracle"})
    localizer = Localizer(m, profile)
    gt = load_queries_gt(root / "queries_gt.txt")
    queries = load_dataset_queries(root)[::2]  # 12 of the 24, for time
    errors = []
    for name, camera in queries:
        prior = oracle_prior_frames(m, gt[name], 10)
        result = localizer.localize(root / "images" / name, camera, prior_frames=prior)
        errors.append(pose_error(result.world_from_camera, gt[name])[0] if result.success else np.inf)
        assert set(result.timings) >= {"features", "matching", "pnp"}
    errors = np.array(errors)
    assert np.mean(errors < 0.01) >= 0.8, errors
    assert np.median(errors) < 0.005, errors
