"""hierloc-bench CLI smoke tests on the shared data."""

import json

import pytest

from hierloc.bench import main


@pytest.mark.slow
def test_localize_with_the_retrieval_prior_on_templering(dataset, tmp_path, capsys):
    """The bench builds its map with keyframe descriptors when the prior is retrieval (it used to
    build one without and end in a traceback)."""
    out = tmp_path / "report.json"
    status = main(["localize", str(dataset("templering")), "--prior", "retrieval", "--num-prior", "5", "--out", str(out)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert "--no-retrieval" not in captured.err
    report = json.loads(out.read_text())
    assert json.loads(captured.out) == report
    assert report["prior"] == "retrieval" and report["runs"]
    for run in report["runs"]:
        assert run["num_prior_frames"] == 5 and run["frames"] == report["queries"] > 0
        assert run["localized"] > 0  # templering's queries are views of the mapped temple
        assert run["timing_ms"]["network"]["p50"] > 0  # the retrieval network did run


@pytest.mark.slow
def test_features_sift_vs_xfeat_on_virtual_gallery(dataset, tmp_path, capsys):
    """``hierloc-bench features``: both maps (the XFeat one multi-scale), both priors, per-frame
    ratios, and the correspondences' precision under the true pose (measured here: SIFT 0.2-0.5 px)."""
    out, maps = tmp_path / "features.json", tmp_path / "maps"
    status = main(["features", str(dataset("virtual_gallery")), "--maps", str(maps), "--out", str(out)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    report = json.loads(out.read_text())["datasets"]["virtual_gallery"]
    assert report["queries"] == 4 and report["maps"]["xfeat"]["descriptor"]["scales"] == [0.7]
    assert set(report["methods"]) == {"sift/oracle", "sift/retrieval", "xfeat/oracle", "xfeat/retrieval"}
    for method in report["methods"].values():
        assert all(0.0 <= v <= 1.0 for v in method["recall"].values())
        assert method["p50_ms"]["features"] > 0
    sift = report["methods"]["sift/oracle"]
    assert sift["localized"] == 4 and 0 < sift["median_inlier_gt_reprojection_px"] < 1.0
    assert set(report["xfeat_over_sift_median_per_frame"]) == {f"{p}/{s}" for p in ("oracle", "retrieval") for s in ("features", "total")}
    # the maps were kept: a second run reuses them
    assert main(["features", str(dataset("virtual_gallery")), "--maps", str(maps)]) == 0
    assert json.loads(capsys.readouterr().out)["datasets"]["virtual_gallery"]["maps"]["sift"]["reused"] is True


def test_the_robot_cli_loads_no_benchmark():
    """`hierloc serve` builds the whole parser: it may define evaluate's arguments, but must not
    import the benchmarks (hierloc.bench imported every verb module once)."""
    import subprocess
    import sys

    code = (
        "import sys, hierloc.cli; hierloc.cli.build_parser(); "
        "print(' '.join(sorted(m for m in sys.modules if m.startswith('hierloc.bench.'))))"
    )
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert set(loaded) <= {"hierloc.bench.evaluate", "hierloc.bench.methods"}, loaded
