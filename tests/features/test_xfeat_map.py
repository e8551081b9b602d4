"""XFeat through the whole pipeline: map build, the map format, refusals of a mismatched profile,
localization on real data."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import write_manifest

from hierloc.cli.main import main
from hierloc.config import load_profile
from hierloc.formats.queries import load_dataset_queries, load_queries_gt
from hierloc.geometry import Camera, pose_error
from hierloc.localize.localizer import Localizer, check_map_descriptors
from hierloc.localize.matching import match_descriptors
from hierloc.localize.priors import oracle_prior_frames
from hierloc.map import MANIFEST, Map, MapError, local_descriptor_info


def tiny_map(kind: str, descriptors: np.ndarray, with_observations: bool = False, scaled: dict | None = None) -> Map:
    """Two keyframes seeing the same points; ``scaled``: {factor: P x 64} (points_descriptor_scaled)."""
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
        obs_descriptor=np.concatenate([descriptors, descriptors]) if with_observations else None,
        metadata={"local_descriptor": local_descriptor_info(kind, None if kind != "xfeat" else "xfeat:test", scales=list(scaled or {}))},
        points_descriptor_scaled=np.stack(list(scaled.values())) if scaled else None,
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
    sift.descriptor = local_descriptor_info("xfeat", "x")
    with pytest.raises(MapError, match="points_descriptor.npy: dtype is uint8, expected float16"):
        sift.validate(tmp_path / "bad")


def test_profile_and_map_of_other_kinds_are_refused():
    rng = np.random.default_rng(1)
    xfeat_map = tiny_map("xfeat", unit_rows(rng, 5))
    sift_map = tiny_map("sift", rng.integers(0, 255, (5, 128)).astype(np.uint8))
    sift_profile, xfeat_profile = load_profile("default"), load_profile("xfeat")
    refused = r"holds xfeat descriptors \(64-d float16.*profile 'default' has features.kind = 'sift'.*--profile xfeat"
    with pytest.raises(ValueError, match=refused):
        Localizer(xfeat_map, sift_profile.replace(localizer={"prior": "oracle"}))
    refused = r"holds sift descriptors \(128-d uint8.*profile 'xfeat' has features.kind = 'xfeat'.*--profile paper"
    with pytest.raises(ValueError, match=refused):
        Localizer(sift_map, xfeat_profile.replace(localizer={"prior": "oracle"}))
    rootsift_map = tiny_map("rootsift", rng.integers(0, 255, (5, 128)).astype(np.uint8))
    with pytest.raises(ValueError, match=r"holds rootsift descriptors.*profile 'xfeat'.*--profile default"):
        Localizer(rootsift_map, xfeat_profile.replace(localizer={"prior": "oracle"}))
    with pytest.raises(ValueError, match="rebuild the map with this model"):
        check_map_descriptors(xfeat_map, xfeat_profile, "xfeat:other")
    check_map_descriptors(xfeat_map, xfeat_profile, "xfeat:test")  # the same weights pass
    check_map_descriptors(xfeat_map, xfeat_profile)  # the profile's weights unknown: the kind decides


def test_xfeat_observation_descriptors_round_trip_and_match(tmp_path):
    """Per-observation descriptors follow the map's kind (float16 x 64 for XFeat), and the
    per-observation path with the mutual check matches them."""
    from types import SimpleNamespace

    from hierloc.localize.matching import Matcher

    rng = np.random.default_rng(3)
    descriptors = unit_rows(rng, 6)
    built = tiny_map("xfeat", descriptors, with_observations=True)
    assert built.keyframe_obs_descriptor.dtype == np.float16 and built.keyframe_obs_descriptor.shape == (12, 64)
    path = built.save(tmp_path / "m")
    manifest = json.loads((path / MANIFEST).read_text())
    record = manifest["local_descriptor"]
    assert (record["kind"], record["dim"], record["dtype"], record["observations"]) == ("xfeat", 64, "float16", True)
    assert record["descriptor_space"] == "xfeat:test"
    loaded = Map.load(path)
    np.testing.assert_array_equal(loaded.keyframe_obs_descriptor, built.keyframe_obs_descriptor)
    config = SimpleNamespace(
        epsilon=0.0, ratio=0.8, max_place_points=100, exact_points_per_check=100, flann_trees=4, flann_checks_base=256, rule="mutual"
    )
    matcher = Matcher(loaded, config, 8, max_frames=2)
    queries = descriptors[[4, 1]] + 0.01 * unit_rows(rng, 2)
    q, p, _, _ = matcher.match_frames(queries.astype(np.float32), np.array([0, 1], np.int32))
    assert sorted(zip(q.tolist(), p.tolist())) == [(0, 4), (1, 1)]  # each pair once, pooled over both keyframes
    q, p, _ = matcher(queries.astype(np.float32), np.arange(6, dtype=np.int32))
    assert q.tolist() == [0, 1] and p.tolist() == [4, 1]
    with pytest.raises(ValueError, match="N x 64"):
        matcher.match_frames(np.zeros((2, 128), np.float32), np.array([0], np.int32))


def test_multiscale_descriptors_round_trip_and_pooled_matching(tmp_path):
    """points_descriptor_scaled: S x P x 64 float16, its factors in local_descriptor.scales; the
    matcher matches the query against every scale and pools the matches, a pair once."""
    from types import SimpleNamespace

    from hierloc.localize.matching import Matcher

    rng = np.random.default_rng(5)
    descriptors, far = unit_rows(rng, 6), unit_rows(rng, 6)
    far[3] = descriptors[3]  # point 3 looks the same at both scales
    built = tiny_map("xfeat", descriptors, scaled={0.7: far})
    assert built.points_descriptor_scaled.dtype == np.float16 and built.points_descriptor_scaled.shape == (1, 6, 64)
    path = built.save(tmp_path / "m")
    assert json.loads((path / MANIFEST).read_text())["local_descriptor"]["scales"] == [0.7]
    loaded = Map.load(path)
    assert loaded.local_descriptor["scales"] == [0.7]
    np.testing.assert_array_equal(loaded.points_descriptor_scaled[0], far.astype(np.float16))
    config = SimpleNamespace(
        epsilon=0.0, ratio=0.8, max_place_points=100, exact_points_per_check=100, flann_trees=4, flann_checks_base=256, rule="mutual"
    )
    # query 0 is point 2 up close, query 1 is point 5 from afar, query 2 is point 3 (both scales)
    queries = (np.stack([descriptors[2], far[5], descriptors[3]]) + 0.01 * unit_rows(rng, 3)).astype(np.float32)
    single = Matcher(tiny_map("xfeat", descriptors), config, 8)
    q, p, _ = single(queries, np.arange(6, dtype=np.int32))
    assert sorted(zip(q.tolist(), p.tolist())) == [(0, 2), (2, 3)]  # one scale: the far view finds nothing
    pooled = Matcher(loaded, config, 8)
    q, p, d = pooled(queries, np.arange(6, dtype=np.int32))
    assert sorted(zip(q.tolist(), p.tolist())) == [(0, 2), (1, 5), (2, 3)]  # (2, 3) matched at both scales: once
    assert len(pooled.last_ratio) == len(q) and (pooled.last_ratio < 0.8).all() and pooled.last_method == "exact+exact"
    q, p, _ = pooled(queries[:0], np.arange(6, dtype=np.int32))
    assert len(q) == len(p) == len(pooled.last_ratio) == 0
    # the record and the array must agree
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["local_descriptor"]["scales"] = []
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"points_descriptor_scaled.npy: local_descriptor scales \[\] but the array is there"):
        Map.load(path)
    manifest["local_descriptor"]["scales"] = [0.7, 0.5]
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"points_descriptor_scaled.npy: shape is \(1, 6, 64\), expected \(2, 6, 64\)"):
        Map.load(path)
    manifest["local_descriptor"]["scales"] = [1.5]
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"local_descriptor scales must be numbers in \(0, 1\)"):
        Map.load(path)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"dim": 128}, r"local_descriptor dim 128 is not that of xfeat descriptors \(64\)"),
        ({"dtype": "uint8"}, r"local_descriptor dtype 'uint8' is not that of xfeat"),
        ({"kind": "surf"}, r"local_descriptor kind 'surf' is not one of"),
        ({"kind": 7}, r"malformed manifest: local_descriptor.kind must be a string or null"),
        ({"dim": "64"}, r"malformed manifest: local_descriptor.dim must be an integer"),
        ({"settings": [1]}, r"malformed manifest: local_descriptor.settings must be an object or null"),
        ({"observations": "yes"}, r"malformed manifest: local_descriptor.observations must be true or false"),
    ],
)
def test_local_descriptor_record_is_checked_at_load(tmp_path, change, message):
    path = tiny_map("xfeat", unit_rows(np.random.default_rng(4), 5)).save(tmp_path / "m")
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["local_descriptor"].update(change)
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=rf"manifest\.json: {message}"):
        Map.load(path)


def test_xfeat_profile_refuses_root_sift(tmp_path):
    from hierloc.config import ProfileError

    own = tmp_path / "p.yaml"
    own.write_text("base: default\nfeatures:\n  kind: xfeat\n")  # the default's root_sift: true inherited
    with pytest.raises(ProfileError, match="root_sift applies to SIFT only.*profiles/xfeat.yaml"):
        load_profile(own)
    assert not load_profile("xfeat").features.root_sift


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
    """Measured (profiles/xfeat.yaml: input 1.25x, 0.7x map scale, sub-pixel; mutual check, USAC,
    pooled places): 4,357 points; 24/24 queries localized with the oracle prior (N=10), 23 within
    1 cm and within 5 mm, median 0.92 mm (input 1.0x without the map scale: 24, 21, 1.7 mm)."""
    root, path = templering_xfeat
    m = Map.load(path, verify=True)
    assert m.local_descriptor["kind"] == "xfeat" and m.points_descriptor.dtype == np.float16
    assert m.num_points > 2500 and not m.has("points_freak")
    assert m.local_descriptor["descriptor_space"].startswith("xfeat:")
    # profiles/xfeat.yaml describes every point at 0.7x too (build.descriptor_scales)
    assert m.local_descriptor["scales"] == [0.7] and m.points_descriptor_scaled.shape == (1, m.num_points, 64)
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
    assert "holds xfeat descriptors" in (err := capsys.readouterr().err) and "--profile xfeat" in err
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


def test_governor_resolutions_are_refused_with_xfeat():
    """XFeat runs fixed-size graphs: a governor that changes resize_max is refused when the
    localizer is made, not on the frame that needs a missing graph."""
    from hierloc.config import load_device

    profile = load_profile("x86-2core")
    assert {s.resize_max for s in load_device("x86-2core").settings} - {profile.features.resize_max}  # the ladder moves it
    xfeat = profile.replace(
        features={"kind": "xfeat", "root_sift": False}, governor={"enabled": True}, localizer={"prior": "oracle"}, stream={"resize_max": 0}
    )  # tracked frames at the graphs' size (the profile rule); the governor's ladder is what is refused here
    xfeat_map = tiny_map("xfeat", unit_rows(np.random.default_rng(5), 5))
    with pytest.raises(ValueError, match="XFeat runs fixed-size graphs.*keep every governor setting at resize_max 640"):
        Localizer(xfeat_map, xfeat)
