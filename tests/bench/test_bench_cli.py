"""hierloc-bench CLI smoke tests on the shared data."""

import json

import numpy as np
import pytest

from hierloc.bench import main
from hierloc.threads import usable_cores


@pytest.mark.slow
def test_localize_with_the_retrieval_prior_on_templering(dataset, tmp_path, capsys):
    """The bench builds its map with keyframe descriptors when the prior is retrieval (it used to
    build one without and end in a traceback)."""
    out, profile = tmp_path / "report.json", tmp_path / "network.yaml"
    profile.write_text("base: default\nretrieval:\n  cascade: none\n")  # the network on every frame (not the thumbnail's first pass)
    status = main(
        ["localize", str(dataset("templering")), "--prior", "retrieval", "--num-prior", "5", "--profile", str(profile), "--out", str(out)]
    )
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
    """`hierloc serve` builds the whole parser: it may define evaluate's arguments (hierloc.eval's
    evaluate and methods, whose imports are lazy), but must not import the benchmarks."""
    import subprocess
    import sys

    code = (
        "import sys, hierloc.cli.main; hierloc.cli.main.build_parser(); "
        "print(' '.join(sorted(m for m in sys.modules if m.startswith(('hierloc.bench', 'hierloc.eval.')))))"
    )
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert set(loaded) <= {"hierloc.eval.evaluate", "hierloc.eval.methods"}, loaded


def test_scale_times_places_and_direct_matching_tiny(capsys):
    """``hierloc-bench scale`` on a tiny map: every (set, rule, epsilon) timed, the approximate
    paths taken where asked (exact_points_per_check 0), the crossover and the place/direct ratios."""
    args = ["scale", "--keyframes", "40", "--points", "4000", "--num-prior", "5", "--place-points", "300", "1000"]
    args += ["--direct-points", "2000", "4000", "--epsilon", "0", "9", "--queries", "200", "--frames", "2", "--direct-frames", "1"]
    args += ["--load-repeats", "0", "--exact-points-per-check", "0", "--budget-ms", "0.000001"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert "load_average_before" in report["machine"] and report["map"]["points"] == 4000
    runs = {(r["set"], r["points"], r["rule"], r["epsilon"]): r for r in report["runs"]}
    assert len(runs) == 4 * 2 * 2
    assert runs[("place", 1000, "mutual", 9.0)]["method"] == ["flann+reverse"]
    assert runs[("place", 1000, "ratio", 9.0)]["method"] == ["flann"]
    assert runs[("direct", 4000, "ratio", 0.0)]["method"] == ["exact"] and runs[("direct", 4000, "ratio", 0.0)]["frames"] == 1
    assert runs[("place", 300, "ratio", 0.0)]["frames"] == 2 and runs[("place", 300, "ratio", 0.0)]["exact_agreement"] is None
    assert 0.0 <= runs[("place", 300, "mutual", 9.0)]["exact_agreement"] <= 1.0
    # a budget nothing fits: the smallest direct map is already over it
    crossover = report["summary"]["crossover"]
    assert len(crossover) == 4 and all(c["first_over_points"] == 2000 and c["last_within_points"] is None for c in crossover)
    ratios = report["summary"]["place_over_direct"]
    assert len(ratios) == 8 and all(r["direct_points"] == 4000 and r["ratio"] > 0 for r in ratios)


def test_scale_crossover_interpolates_between_the_bracketing_sizes():
    from hierloc.bench.localizer import _crossover

    assert _crossover([10, 50, 100], [20.0, 80.0, 180.0], 100.0) == {
        "first_over_points": 100,
        "last_within_points": 50,
        "interpolated_points": 60,
    }
    assert _crossover([10, 50], [20.0, 80.0], 100.0) == {"first_over_points": None, "last_within_points": 50, "interpolated_points": None}
    assert _crossover([], [], 100.0)["last_within_points"] is None


def test_scale_place_of_size_is_distinct_points_of_consecutive_keyframes():
    from hierloc.bench.localizer import _place_of_size
    from hierloc.tools.synthetic import synthetic_map

    built = synthetic_map(30, 3000, seed=2)
    first = built.keyframe_points(5)
    place = _place_of_size(built, 5, len(first) + 10)
    assert place.dtype == np.int32 and len(place) == len(np.unique(place)) == len(first) + 10
    assert set(place[: len(first)].tolist()) == set(first.tolist())  # the start keyframe's points first
    # from the last keyframe: the run goes on backwards and still reaches the size
    assert len(_place_of_size(built, 29, 2000)) == 2000
    assert len(_place_of_size(built, 0, 10**6)) == built.num_points  # a size above the map: every point once


@pytest.mark.slow
def test_latency_runs_both_modes_against_the_sift_reference(dataset, tmp_path, capsys):
    out = tmp_path / "latency.json"
    status = main(["latency", str(dataset("templering")), "--queries", "4", "--tracking-rung", "0:0", "--out", str(out)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    report = json.loads(out.read_text())
    assert report["queries"] == 4 and report["sgemm_one_thread"]["gflops"] > 0
    assert report["sift_reference"]["before"]["frames"] == 4 and report["sift_reference"]["after"]["p50_ms"] > 0
    for mode in ("per_frame", "stream", "stream_rung"):
        run = report["runs"][mode]
        assert run["sift_interleaved"]["frames"] == 4
        assert run["timing_ms"]["features"]["share"] == 1.0 and run["timing_ms"]["total"]["p50"] > 0
        sift = run["sift_interleaved"]["p50_ms"]
        assert run["over_sift_p50"]["p50"] == pytest.approx(run["timing_ms"]["total"]["p50"] / sift, abs=2e-3)
    # every core for SIFT, the network beside it on its own thread
    assert report["runs"]["per_frame"]["threads"]["opencv"] == usable_cores()
    assert report["runs"]["stream"]["threads"]["opencv"] == 2  # stream.tracking_threads, once
    # the profile's tracking rung (480 px) beside the full setting asked for
    assert report["runs"]["stream"]["tracking_rung"] == {"max_keypoints": 1500, "resize_max": 480}
    assert report["runs"]["stream_rung"]["tracking_rung"] == {"max_keypoints": 0, "resize_max": 0}
    # each stream's background checks, by what decided them (4 frames: none due yet, but counted)
    for mode in ("stream", "stream_rung"):
        assert report["runs"][mode]["background_checks"] == {"by_first_pass": 0, "by_network": 0}
    assert "background_checks" not in report["runs"]["per_frame"]
    assert main(["latency", str(dataset("templering")), "--queries", "-1"]) != 0
    assert main(["latency", str(dataset("templering")), "--tracking-rung", "480"]) != 0
    assert "--tracking-rung must be KP:PX" in capsys.readouterr().err


@pytest.mark.data
def test_retrieval_bench_runs_the_resized_students_beside_the_default(dataset, capsys):
    """issue 31: --input-sizes adds the shipped graphs of that input as methods of the same run."""
    status = main(["retrieval", str(dataset("templering")), "--methods", "student_int8", "--input-sizes", "288x384", "--threads", "1"])
    report = json.loads(capsys.readouterr().out)
    assert status == 0 and set(report["methods"]) == {"student_int8", "student_int8@288x384"}
    assert report["methods"]["student_int8@288x384"]["name"] == "mobilenetvlad_w1_densevlad256_288x384_static_int8"
    assert report["time_per_image_ms"]["student_int8@288x384"]["images"] == report["time_per_image_ms"]["student_int8"]["images"] > 0
    assert main(["retrieval", str(dataset("templering")), "--student-int8", "x.onnx", "--input-sizes", "288x384"]) != 0
    assert "--student-int8 is 'x.onnx'" in capsys.readouterr().err


def test_grow_merge_sfm_refuses_the_update_options(capsys):
    """``grow --merge-sfm`` runs no map update: its options are refused, not ignored (before any work)."""
    for flag in (["--keyframe-rule"], ["--no-map-images"], ["--min-inliers", "30"], ["--frame-interval", "0.4"]):
        status = main(["grow", "no-such-dataset", "--merge-sfm", *flag])
        err = capsys.readouterr().err
        assert status != 0 and flag[0] in err and "not to the merge" in err, (flag, err)


def _latency_run(total_p50, total_p95, sift_p50, network_share=None):
    stages = {"features": {"p50": 20.0, "p95": 25.0, "share": 1.0}, "total": {"p50": total_p50, "p95": total_p95, "share": 1.0}}
    run = {
        "timing_ms": stages,
        "sift_interleaved": {"p50_ms": sift_p50},
        "over_sift_p50": {"p50": round(total_p50 / sift_p50, 3), "p95": round(total_p95 / sift_p50, 3)},
    }
    return run if network_share is None else {**run, "network_share": network_share}


def test_the_results_page_gives_the_latency_table_of_each_timed_map():
    """Issue 31: the latency table in docs/RESULTS.md (``hierloc-bench results --latency``): exact cells on a known
    report, a stage a run did not time as "-", nothing without reports."""
    from hierloc.bench.latency import latency_markdown

    report = {"runs": {"per_frame": _latency_run(40.0, 50.0, 20.0), "stream": _latency_run(25.0, 36.0, 20.0, 0.05)}}
    report["sgemm_one_thread"] = {"gflops": 79.2}
    lines = latency_markdown({"tum_rpy": report})
    assert lines[0] == "## A frame's cost against its own features"
    row = next(line for line in lines if line.startswith("| tum_rpy | 20.0"))
    assert row == "| tum_rpy | 20.0 / 20.0 ms | 40.0 / 50.0 ms | 2.00x | 25.0 / 36.0 ms | 1.25 / 1.80x | 5.0 % | 79 GFLOP/s |"
    assert "| tum_rpy | per frame | 20.00 | - | - | - | - | - | 40.00 |" in lines
    assert "| tum_rpy | stream | 20.00 | - | - | - | - | - | 25.00 |" in lines
    assert latency_markdown({}) == []


def test_results_refuses_a_latency_dataset_it_does_not_evaluate(tmp_path, capsys):
    assert main(["results", "--out", str(tmp_path), "--datasets", "herzjesu", "--latency", "tum_rpy"]) == 2
    assert "--latency tum_rpy: not among --datasets" in capsys.readouterr().err
    assert not (tmp_path / "RESULTS.md").exists()  # refused before any work
