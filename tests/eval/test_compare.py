"""Issue 8: the hloc-style reference, precision against another scene's map, the compare verb."""

import sys

import numpy as np
import pytest

from hierloc.bench.compare import parse_method
from hierloc.config import ProfileError, load_profile
from hierloc.eval import hloc
from hierloc.formats.dataset import load_dataset
from hierloc.geometry import pose_error
from hierloc.localize.localizer import Localizer
from hierloc.localize.priors import oracle_prior_frames

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def templering(dataset, templering_map):
    from hierloc.map import Map

    map_images, queries, gt = load_dataset(dataset("templering"))
    return Map.load(templering_map), map_images, queries, gt


def test_hloc_reference_on_templering(templering):
    pytest.importorskip("pycolmap", reason="pycolmap (the [baselines] extra, x86 only) is not installed")
    from hierloc.images import read_image

    built, map_images, queries, gt = templering
    reference = hloc.HlocReference(built, [path for _, path, _, _ in map_images], load_profile("default"))
    # Every map observation is found again among the re-extracted keypoints.
    assert reference.lifted_fraction > 0.99
    within = 0
    for name, path, camera in queries[:6]:
        result = reference.localize(read_image(path), camera, oracle_prior_frames(built, gt[name], 10))
        assert set(result.timings) >= {"features", "matching", "pnp", "total"}
        assert result.timings["network"] == 0.0  # no retrieval cost in the reference
        if result.success:
            assert result.num_inliers <= result.num_matches
            np.testing.assert_allclose(result.world_from_camera @ result.camera_from_world, np.eye(4), atol=1e-9)
            within += pose_error(result.world_from_camera, gt[name])[0] < 0.005
    assert within >= 5


def test_hloc_reference_skips_without_pycolmap(monkeypatch, templering):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap now raises ImportError
    ok, why = hloc.available()
    assert not ok and "[baselines]" in why
    with pytest.raises(RuntimeError, match="baselines"):
        hloc.HlocReference(templering[0], [], load_profile("default"))


def test_other_scenes_queries_do_not_localize(templering, dataset):
    """Precision: queries of herzjesu and kitti_b against the templering map, every keyframe as
    prior (the widest search, so the most chances of a wrong pose) stay <= 10 % localized."""
    from hierloc.images import read_image

    built = templering[0]
    localizer = Localizer(built, load_profile("default").replace(localizer={"prior": "all"}))
    foreign = []
    for name in ("herzjesu", "kitti_b"):
        _, queries, _ = load_dataset(dataset(name))
        foreign += queries[:8]
    localized = sum(localizer.localize(read_image(path), camera).success for _, path, camera in foreign)
    assert len(foreign) == 16
    assert localized <= 0.1 * len(foreign), localized


def test_own_queries_still_localize_with_the_acceptance_test(templering):
    from hierloc.images import read_image

    built, _, queries, gt = templering
    localizer = Localizer(built, load_profile("default").replace(localizer={"prior": "oracle"}))
    ok = 0
    for name, path, camera in queries[:6]:
        result = localizer.localize(read_image(path), camera, prior_frames=oracle_prior_frames(built, gt[name], 10))
        ok += result.success and pose_error(result.world_from_camera, gt[name])[0] < 0.005
    assert ok >= 5


def test_method_specs():
    method = parse_method("paper,pose.solver=usac,pose.reprojection_error_px=12,build.num_pairs=10")
    assert method.profile.pose.solver == "usac" and method.profile.pose.reprojection_error_px == 12.0
    assert method.profile.build.num_pairs == 10
    assert parse_method("hloc").is_hloc
    with pytest.raises(ValueError, match="section.key=value"):
        parse_method("default,solver")
    with pytest.raises(ProfileError, match="rule"):
        parse_method("default,matching.rule=both")


def test_compare_cli_smoke(dataset, tmp_path, monkeypatch, capsys):
    """``hierloc-bench compare`` end to end on three templering queries, oracle prior."""
    import json

    from hierloc.bench.cli import main

    monkeypatch.setenv("HIERLOC_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "compare.json"
    methods = ["hloc", "default", "default,localizer.place_loop=best"]  # one map: the default's
    status = main(
        [
            "compare",
            str(dataset("templering")),
            "--prior",
            "oracle",
            "--methods",
            *methods,
            "--max-queries",
            "3",
            "--out",
            str(out),
        ]
    )
    assert status == 0
    report = json.loads(out.read_text())
    assert report["queries"] == 3 and report["thresholds_m"] == [0.002, 0.005, 0.01]
    rows = report["priors"]["oracle"]["methods"]
    assert set(rows) == set(methods)
    for spec in methods[1:]:
        assert rows[spec]["localized"] >= 2
        assert rows[spec]["timing_ms"]["total"]["p50"] > 0
    if "skipped" in rows["hloc"]:
        assert "[baselines]" in rows["hloc"]["skipped"]
    else:
        assert rows["hloc"]["localized"] >= 2 and "total_with_retrieval" not in rows["hloc"]["timing_ms"]
    assert json.loads(capsys.readouterr().out)["dataset"] == str(dataset("templering"))
