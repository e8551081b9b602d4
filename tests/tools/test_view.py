"""hierloc map view (issue 30): one self-contained HTML file, drawn by a real headless browser.

The browser test needs Debian's chromium (``apt-get install chromium``; helpers.screenshot)."""

from __future__ import annotations

import json
import re
import sys

import numpy as np
import pytest

pytest.importorskip("plotly")

from helpers import external_urls, plot_area_drawn, require_chromium, scene_share, screenshot  # noqa: E402

from hierloc.bench.view import synthetic_map, synthetic_records  # noqa: E402
from hierloc.formats.poses import encode  # noqa: E402
from hierloc.tools.view import PLOT_ID, map_figure, write_map_view  # noqa: E402

#: The page reports its traces on the console once drawn (read from chromium's log).
TRACES_SCRIPT = f"console.log('hierloc-traces ' + document.getElementById('{PLOT_ID}').data.length);"


@pytest.fixture(scope="module")
def small_view(tmp_path_factory):
    """A synthetic map (40 keyframes, 3,000 points) and 60 replay-like records on it."""
    root = tmp_path_factory.mktemp("view")
    map_path = root / "map"
    synthetic_map(40, 3000).save(map_path)
    records = synthetic_records(synthetic_map(40, 3000), 60)
    poses = root / "poses.jsonl"
    poses.write_bytes(b"".join(encode(r) for r in records))
    return map_path, poses, records


def test_map_view_is_one_file_that_loads_nothing(small_view, tmp_path, run_hierloc):
    map_path, poses, records = small_view
    out = tmp_path / "view.html"
    status, stdout, _ = run_hierloc("map", "view", map_path, "--poses", poses, "--max-points", 1000, "--out", out)
    assert status == 0
    shown = json.loads(stdout)
    assert shown["bytes"] == out.stat().st_size and shown["points_shown"] == 1000 and shown["points"] == 3000
    html = out.read_text()
    assert external_urls(html) == []
    assert "<script src" not in html.replace('<script src="data:', "")  # the library is inline, not a file beside it
    assert len(html) > 3_000_000  # plotly.js itself is in the file
    # points, keyframes, the poses, the not-localized ones (1 in 10 fail and have truth), the truth
    assert shown["traces"] == 5
    assert shown["pose_files"] == {"poses.jsonl": len(records)}
    copy = tmp_path / "again.jsonl"
    copy.write_bytes(poses.read_bytes())
    status, stdout, _ = run_hierloc("map", "view", map_path, "--poses", poses, copy, "--out", out)
    assert status == 0 and json.loads(stdout)["traces"] == 2 + 2 * 2 + 1  # one trajectory per file, one truth


def test_figure_content_follows_the_flags(small_view):
    from hierloc.map import Map

    map_path, _, records = small_view
    m = Map.load(map_path)
    figure = map_figure(m, {"a": records}, max_points=500)
    points, keyframes, poses, missed, truth = figure.data
    assert len(points.x) == 500
    assert len(keyframes.x) == 16 * m.num_keyframes
    localized = [r for r in records if r["success"]]
    assert len(poses.x) == len(localized) and len(missed.x) == len(records) - len(localized)
    np.testing.assert_allclose(np.asarray(poses.marker.color, dtype=float), [r["position_error_m"] for r in localized], rtol=1e-6)
    assert "position error" in poses.text[0] and "inliers 100" in poses.text[0] and "path places" in poses.text[0]
    by_height = map_figure(m, {}, max_points=500, color_by="height").data[0].marker.color
    assert not np.allclose(np.asarray(by_height, dtype=float), np.asarray(points.marker.color, dtype=float))
    assert len(map_figure(m, {"a": records, "b": records}).data) == 2 + 2 * 2 + 1


def test_a_map_far_from_the_origin_keeps_its_centimetres():
    """float32 coordinates (compact in the file) are drawn relative to a rounded origin, named on the axes."""
    offset = np.array([500_000.0, 5_000_000.0, 0.0])  # UTM-like
    far = synthetic_map(10, 200, offset=offset)
    near = synthetic_map(10, 200)
    drawn = map_figure(far, {}).data[0]
    np.testing.assert_allclose(np.asarray(drawn.x, dtype=float), np.asarray(map_figure(near, {}).data[0].x, dtype=float), atol=1e-3)
    assert map_figure(far, {}).layout.scene.yaxis.title.text == "y - 5000000"


def test_truth_file_colours_records_without_truth(small_view, tmp_path):
    from hierloc.formats.queries import write_queries_gt
    from hierloc.geometry import invert_pose

    map_path, _, records = small_view
    bare = [{k: v for k, v in r.items() if k not in ("truth", "position_error_m", "rotation_error_deg")} for r in records]
    poses = tmp_path / "served.jsonl"
    poses.write_bytes(b"".join(encode(r) for r in bare))
    gt = write_queries_gt(tmp_path / "queries_gt.txt", {r["name"]: invert_pose(np.asarray(r["truth"])) for r in records})
    out = tmp_path / "view.html"
    without = write_map_view(map_path, out, [poses])
    assert without["traces"] == 3  # no truth: no error colours, no not-localized crosses, no truth line
    with_truth = write_map_view(map_path, out, [poses], truth=gt)
    assert with_truth["traces"] == 5


def test_bad_input_is_one_line(small_view, tmp_path, run_hierloc, monkeypatch):
    map_path, poses, _ = small_view
    bad = tmp_path / "bad.jsonl"
    bad.write_text(poses.read_text().splitlines()[0] + "\n{not json\n" + poses.read_text().splitlines()[1] + "\n")
    status, _, err = run_hierloc("map", "view", map_path, "--poses", bad, "--out", tmp_path / "v.html")
    assert status == 2 and f"{bad}:2: not a JSON line" in err and "Traceback" not in err
    status, _, err = run_hierloc("map", "view", map_path, "--out", tmp_path / "v.png")
    assert status == 2 and "name it .html" in err
    status, _, err = run_hierloc("map", "view", tmp_path / "nothing", "--out", tmp_path / "v.html")
    assert status == 2 and not (tmp_path / "v.html").exists()
    monkeypatch.setitem(sys.modules, "plotly", None)  # as if the [plot] extra were not installed
    status, _, err = run_hierloc("map", "view", map_path, "--out", tmp_path / "v.html")
    assert status == 2 and 'pip install "hierloc[plot]"' in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_map_view_renders_in_a_browser(templering_map, dataset, tmp_path, run_hierloc):
    """A real map and a real replay, drawn by chromium: the plot area is not blank and the page has
    the traces the figure was written with."""
    require_chromium()  # before the replay: skip (or fail) at once
    root = dataset("templering")
    poses = tmp_path / "poses.jsonl"
    status, _, _ = run_hierloc(
        "replay", "--map", templering_map, "--images", root / "images", "--queries", root / "queries_with_intrinsics.txt",
        "--gt", root / "queries_gt.txt", "--prior", "all", "--out", poses,
    )  # fmt: skip
    assert status == 0
    out = tmp_path / "map_view.html"
    shown = write_map_view(templering_map, out, [poses], post_script=TRACES_SCRIPT)
    log = screenshot(out, tmp_path / "map_view.png")
    traces = re.search(r"hierloc-traces (\d+)", log)
    assert traces, f"the page never reported its traces: {log[-500:]}"
    assert int(traces.group(1)) == shown["traces"]
    assert plot_area_drawn(tmp_path / "map_view.png") > 0.005  # points, frusta, poses on the scene
    assert scene_share(tmp_path / "map_view.png") > 0.05  # the 3D scene itself
