"""hierloc evaluate (hierloc.eval.evaluate and its methods, report, plots)."""

from __future__ import annotations

import builtins
import json
import re
import shutil

import numpy as np
import pytest

from hierloc.build.builder import build_map
from hierloc.config import load_profile
from hierloc.eval.evaluate import OBJECT_THRESHOLDS_M, evaluate
from hierloc.eval.methods import METHOD_IDS, METHODS, resolve_methods
from hierloc.eval.report import markdown_table, summarize
from hierloc.formats.dataset import load_dataset
from hierloc.formats.tum import read_tum
from hierloc.map import Map

# templering: 7 map views (templeR0002..0014, every other one) and 3 odd query views between them.
MAP_VIEWS = range(2, 15)
QUERY_VIEWS = (3, 7, 11)


def _view(name: str) -> int:
    return int(name[len("templeR") : len("templeR") + 4])


@pytest.fixture(scope="module")
def small(dataset, tmp_path_factory):
    """A map with FREAK and keyframe global descriptors, its query list and ground truth."""
    root = dataset("templering")
    map_images, queries, gt = load_dataset(root)
    evaluation = load_profile("default").replace(build={"freak": True})  # FREAK for the Direct+FREAK baseline
    built, _ = build_map([kf for kf in map_images if _view(kf.name) in MAP_VIEWS], evaluation, progress=False, retrieval=True)
    queries = [(name, camera) for name, _, camera in queries if _view(name) in QUERY_VIEWS]
    return built, root / "images", queries, gt


# --- the methods, end to end ---------------------------------------------------------------------
def test_every_method_returns_poses(small, tmp_path):
    built, images, queries, gt = small
    report = evaluate(built, images, queries, gt, tmp_path, methods=["all"], progress=False, plots=False)
    assert set(report["methods"]) == set(METHOD_IDS)
    ran = [m for m, row in report["methods"].items() if "skipped" not in row]
    # hloc waits for issue 8's module (or pycolmap); everything else runs on this map.
    assert set(ran) >= {"direct_freak", "mnv_freak", "mnv_sift", "perfect_sift", "direct_sift"}
    assert report["thresholds_m"] == list(OBJECT_THRESHOLDS_M)
    for method in ran:
        row = report["methods"][method]
        assert row["queries"] == 3
        # measured: 3/3 within 5 mm for every method on these views; floor 2 localized
        assert row["localized"] >= 2, (method, row["failures"])
        assert row["median_position_error_m"] < 0.005, method
        assert set(row["recall"]) == {"0.002m", "0.005m", "0.01m"} == set(row["precision"])
        lines = (tmp_path / method / "poses.jsonl").read_text().splitlines()
        records = [json.loads(line) for line in lines]
        assert [r["name"] for r in records] == [n for n, _ in queries]
        localized = [r for r in records if r["success"]]
        tum = read_tum(tmp_path / method / "trajectory.tum")
        assert len(tum) == len(localized) == row["localized"]
        for (timestamp, pose), record in zip(tum, localized):
            assert timestamp == record["frame"] and record["schema"] == 1
            np.testing.assert_allclose(pose, record["world_from_camera"], atol=1e-9)
    assert report["methods"]["direct_freak"]["timing_ms"]["network"]["p50"] == 0.0
    # MNV retrieves: its global search (the thumbnail's first pass or the network's, and the re-rank) ran on every frame
    assert report["methods"]["mnv_sift"]["timing_ms"]["global_search"]["p50"] > 0.0
    assert report["methods"]["direct_freak"]["timing_ms"].get("global_search", {"p50": 0.0})["p50"] == 0.0
    assert json.loads((tmp_path / "report.json").read_text())["methods"].keys() == report["methods"].keys()
    table = (tmp_path / "report.md").read_text()
    assert "| Recall @ 5 mm |" in table and "Direct+FREAK" in table


def test_resume_runs_only_what_is_missing(small, tmp_path):
    built, images, queries, gt = small
    evaluate(built, images, queries[:2], gt, tmp_path, methods=["perfect_sift"], progress=False, plots=False)
    path = tmp_path / "perfect_sift" / "poses.jsonl"
    first = path.read_text().splitlines()
    marked = json.loads(first[0])
    marked["reason"] = "kept by resume"
    path.write_text("\n".join([json.dumps(marked), first[1]]) + "\n" + '{"name": "torn')  # a torn last line
    report = evaluate(built, images, queries, gt, tmp_path, methods=["perfect_sift"], resume=True, progress=False, plots=False)
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["name"] for r in records] == [n for n, _ in queries]
    assert records[0]["reason"] == "kept by resume"  # not run again
    assert report["methods"]["perfect_sift"]["queries"] == 3


def test_method_registry():
    assert METHOD_IDS == ("direct_freak", "mnv_freak", "mnv_sift", "perfect_sift", "direct_sift", "mnv_sift_stream", "hloc")
    assert resolve_methods(["all"]) == list(METHOD_IDS)
    assert resolve_methods(["mnv_sift", "mnv_sift", "hloc"]) == ["mnv_sift", "hloc"]
    with pytest.raises(ValueError, match="unknown method"):
        resolve_methods(["nope"])
    assert METHODS["mnv_sift"].paper_recall == 0.385 and METHODS["direct_sift"].paper_recall is None


def test_unavailable_methods_are_skipped_with_the_reason(small, tmp_path):
    built = small[0]
    arrays = {k: v for k, v in built.arrays.items() if k not in ("points_freak", "keyframe_global_pca")}
    bare = Map(built.keyframe_names, built.cameras, arrays, built.units, dict(built.metadata), descriptor=built.descriptor)
    assert "points_freak" in METHODS["direct_freak"].available(bare)[1]
    assert not METHODS["mnv_sift"].available(bare)[0]
    report = evaluate(
        bare, small[1], small[2][:1], small[3], tmp_path, methods=["direct_freak", "mnv_sift", "direct_sift"], progress=False, plots=False
    )
    assert "points_freak" in report["methods"]["direct_freak"]["skipped"]
    assert "skipped" in report["methods"]["mnv_sift"]
    assert report["methods"]["direct_sift"]["queries"] == 1
    assert "`direct_freak` skipped" in markdown_table(report)


def test_missing_ground_truth_is_a_clear_error(small, tmp_path):
    built, images, queries, gt = small
    with pytest.raises(ValueError, match="no ground truth"):
        evaluate(built, images, queries, {}, tmp_path, methods=["direct_sift"], progress=False, plots=False)
    with pytest.raises(ValueError, match="image folder"):
        evaluate(built, tmp_path / "none", queries, gt, tmp_path, progress=False, plots=False)


# --- the report's metrics ------------------------------------------------------------------------
def _record(name, error, success=True, inliers=0, found=1, tried=1, total=10.0, path="places"):
    return {
        "path": path if success else "",
        "name": name,
        "success": success,
        "position_error_m": error if success else None,
        "rotation_error_deg": (error * 10 if success else None),
        "inliers": inliers,  # schema 1 (hierloc.localize.records)
        "places_found": found,
        "places_tried": tried,
        "timings_ms": {"total": total, "features": total / 2},
    }


def test_report_metrics_equal_a_hand_computation():
    records = [
        _record("a", 0.03, inliers=100, found=2, tried=1, total=10.0),
        _record("b", 0.07, inliers=50, found=3, tried=2, total=20.0),
        _record("c", 0.20, inliers=30, found=0, tried=0, total=30.0, path="rerank"),  # the re-rank's pose: no places formed
        _record("d", None, success=False, found=4, tried=4, total=40.0),
        _record("e", 0.5, inliers=20, found=1, tried=1, total=50.0),
    ]
    row = summarize(records, (0.05, 0.1, 0.25))
    assert row["queries"] == 5 and row["localized"] == 4
    # within 5 cm: a; 10 cm: a, b; 25 cm: a, b, c -- of 5 queries (recall) and of 4 localized (precision)
    assert row["recall"] == {"0.05m": 1 / 5, "0.1m": 2 / 5, "0.25m": 3 / 5}
    assert row["precision"] == {"0.05m": 1 / 4, "0.1m": 2 / 4, "0.25m": 3 / 4}
    assert row["median_position_error_m"] == pytest.approx((0.07 + 0.20) / 2)
    assert row["median_rotation_error_deg"] == pytest.approx((0.7 + 2.0) / 2)
    assert row["inlier_matches"] == pytest.approx((100 + 50 + 30 + 20) / 4)
    assert row["places_retrieved"] == pytest.approx((2 + 3 + 4 + 1) / 4)  # every query that formed places (not c)
    assert row["places_evaluated_until_success"] == pytest.approx((1 + 2 + 0 + 1) / 4)  # localized only
    assert row["posed_by_rerank"] == pytest.approx(1 / 4)  # c: the re-rank's pose, of the 4 localized
    assert row["timing_ms"]["total"] == {"p50": 30.0, "p95": pytest.approx(48.0)}  # numpy's linear percentile
    assert row["total_ms_p50"] == 30.0 and row["timing_ms"]["pnp"] == {"p50": 0.0, "p95": 0.0}
    placed = summarize([_record("a", 0.03), _record("b", 0.07)], (0.05, 0.1, 0.25))
    table = markdown_table({"methods": {"mnv_sift": row, "perfect_sift": placed}, "thresholds_m": [0.05, 0.1, 0.25]})
    assert "| posed by the re-rank, no place evaluated (localized) | 25.0 % | 0.0 % |" in table
    assert "posed by the re-rank" not in markdown_table({"methods": {"perfect_sift": placed}, "thresholds_m": [0.05, 0.1, 0.25]})


def test_report_of_nothing_localized_and_empty():
    row = summarize([_record("a", None, success=False)], (0.1,))
    assert row["recall"] == {"0.1m": 0.0} == row["precision"]
    assert row["median_position_error_m"] is None and row["inlier_matches"] is None and row["posed_by_rerank"] is None
    assert summarize([], (0.1,))["queries"] == 0


# --- plots ---------------------------------------------------------------------------------------
def test_plots_are_written(small, tmp_path):
    pytest.importorskip("matplotlib")
    built, images, queries, gt = small
    report = evaluate(built, images, queries[:2], gt, tmp_path, methods=["direct_sift", "perfect_sift"], progress=False)
    for name in ("cdf", "topview"):
        data = (tmp_path / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
        assert report["plots"][name].endswith(f"{name}.png")
    assert "![cdf](cdf.png)" in (tmp_path / "report.md").read_text()


def test_report_html_is_one_page_with_table_plots_and_3d_view(small, tmp_path):
    """report.html (issue 30): the table, both plots inlined and the 3D view of every method's
    poses, loading nothing from outside."""
    pytest.importorskip("matplotlib")
    pytest.importorskip("plotly")
    from helpers import external_urls

    built, images, queries, gt = small
    evaluate(built, images, queries[:2], gt, tmp_path, methods=["direct_sift", "perfect_sift"], progress=False, name="templering")
    page = (tmp_path / "report.html").read_text()
    assert external_urls(page) == []
    assert "<td>Recall @ 5 mm</td>" in page and "<th>Direct+SIFT (all keyframes)</th>" in page
    assert (
        page.count("<img alt=")
        == 2
        == page.count('<img alt="cdf" src="data:image/png;base64,') + page.count('<img alt="topview" src="data:image/png;base64,')
    )
    # points, keyframes, then per method its poses (every query localized: no crosses), the truth
    names = re.findall(r'"name":"([^"]*)"', page)
    shown = f"{built.num_points:,}"
    assert names == [
        f"points ({shown} of {shown})",
        f"keyframes ({built.num_keyframes})",
        "Direct+SIFT (all keyframes): 2 of 2 localized",
        "Perfect+SIFT: 2 of 2 localized",
        "truth (2)",
    ]


@pytest.mark.slow
def test_report_html_renders_in_a_browser(small, tmp_path):
    pytest.importorskip("matplotlib")
    pytest.importorskip("plotly")
    from helpers import plot_area_drawn, require_chromium, scene_share, screenshot

    require_chromium()  # before the evaluation: skip (or fail) at once
    built, images, queries, gt = small
    evaluate(built, images, queries, gt, tmp_path, methods=["direct_sift", "perfect_sift"], progress=False, name="templering")
    log = screenshot(tmp_path / "report.html", tmp_path / "report_html.png", size=(1200, 1600))
    assert "Uncaught" not in log, log[-500:]
    assert plot_area_drawn(tmp_path / "report_html.png") > 0.01
    assert scene_share(tmp_path / "report_html.png") > 0.03  # the 3D view (the plots are PNGs on white)


def test_plots_skipped_with_the_message_without_matplotlib(small, tmp_path, monkeypatch, caplog):
    real_import = builtins.__import__

    def no_matplotlib(name, *args, **kwargs):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError("No module named 'matplotlib'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    built, images, queries, gt = small
    with caplog.at_level("WARNING", logger="hierloc"):
        report = evaluate(built, images, queries[:1], gt, tmp_path, methods=["direct_sift"], progress=False)
    assert report["plots"] == {}
    assert not (tmp_path / "cdf.png").exists() and not (tmp_path / "topview.png").exists()
    assert any('pip install "hierloc[plot]"' in r.getMessage() for r in caplog.records)


# --- the command line ----------------------------------------------------------------------------
def test_cli_evaluate(small, tmp_path, capsys):
    from hierloc.cli.main import main
    from hierloc.formats.queries import write_queries_gt, write_query_list
    from hierloc.geometry import invert_pose

    built, images, queries, gt = small
    built.save(tmp_path / "map")
    write_query_list(tmp_path / "q.txt", queries[:1])
    write_queries_gt(tmp_path / "gt.txt", {n: invert_pose(gt[n]) for n, _ in queries[:1]})
    args = [
        "evaluate",
        "--map",
        str(tmp_path / "map"),
        "--images",
        str(images),
        "--queries",
        str(tmp_path / "q.txt"),
        "--gt",
        str(tmp_path / "gt.txt"),
        "--methods",
        "direct_sift",
        "--out",
        str(tmp_path / "out"),
        "--thresholds",
        "0.01",
        "--no-plots",
    ]
    assert main([*args, "--name", "the small scene"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["direct_sift"]["recall"].keys() == {"0.01m"}
    assert summary["direct_sift"]["place_recall"] is None  # every keyframe: no prior to measure (not a recall of 0)
    assert (tmp_path / "out" / "report.md").read_text().splitlines()[0] == "# hierloc evaluate: the small scene"
    assert main([*args[:-2], "0", "--no-plots"]) == 2  # a bad threshold: one line, no traceback
    assert "thresholds must be > 0" in capsys.readouterr().err


def test_records_carry_the_place_sizes_the_report_reads():
    """Schema-1 records keep the localizer's place sizes (``place_points``), which the evaluation
    report's place_points_p50 reads."""
    from hierloc.eval.report import summarize
    from hierloc.formats.poses import make_record

    result = {"success": True, "world_from_camera": np.eye(4).tolist(), "num_inliers": 40, "place_points": [300, 120], "timings_ms": {}}
    record = make_record(0, "a", 1.0, 2.0, 0, result, {})
    assert record["place_points"] == [300, 120] and record["inliers"] == 40
    record.update(position_error_m=0.01, rotation_error_deg=0.1, places_found=2, places_tried=2)
    row = summarize([record], (0.05,))
    assert row["place_points_p50"] == 420 and row["first_place_points_p50"] == 300


def test_a_query_image_that_cannot_be_read_is_recorded_in_every_method_and_the_run_goes_on(small, tmp_path):
    # issue 27 item 5: evaluate's frames go through hierloc.stream.sequence like replay's; a bad image
    # used to end the whole run
    built, images, queries, gt = small
    folder = tmp_path / "images"
    folder.mkdir()
    for name, _ in queries:
        shutil.copyfile(images / name, folder / name)
    broken = queries[1][0]
    (folder / broken).write_bytes(b"not an image")
    report = evaluate(built, folder, queries, gt, tmp_path / "out", methods=["perfect_sift", "direct_sift"], progress=False, plots=False)
    for method in ("perfect_sift", "direct_sift"):
        records = [json.loads(line) for line in (tmp_path / "out" / method / "poses.jsonl").read_text().splitlines()]
        assert [r["name"] for r in records] == [n for n, _ in queries]
        bad = records[1]
        assert not bad["success"] and "bad input" in bad["reason"] and broken in bad["reason"]
        assert bad["truth"] is not None and bad["position_error_m"] is None
        assert records[0]["success"] and records[2]["success"]
        assert report["methods"][method]["queries"] == 3 and report["methods"][method]["localized"] == 2
    again = evaluate(built, folder, queries, gt, tmp_path / "out", methods=["perfect_sift"], resume=True, progress=False, plots=False)
    assert again["methods"]["perfect_sift"]["localized"] == 2  # resumed past the bad frame's record, nothing re-run
