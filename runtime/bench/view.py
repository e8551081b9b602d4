"""``hierloc-bench view``: how long the map view takes to write and to open in a headless browser.

The map is a given one (``--map``, e.g. tum_rpy's) or a synthetic one of ``--keyframes`` keyframes
and ``--points`` points (random points, a ring of keyframes, two to five keyframes per track), with
``--records`` pose records on it. Writing: ``hierloc map view``'s own function, wall clock. Opening:
Debian's chromium, headless, one process per try; the page writes ``performance.now()`` into its
title once ``Plotly.newPlot`` has drawn (the HTML's post-script), read back with ``--dump-dom``.
"""

from __future__ import annotations

import json
import re
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..log import get_logger

log = get_logger("bench.view")

#: Run after the figure is drawn: the time from navigation start to the drawn plot, on the console.
TIMING_SCRIPT = "console.log('hierloc-rendered ' + performance.now().toFixed(1));"
RENDERED = re.compile(r"hierloc-rendered ([0-9.]+)")


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def chromium_command(chromium: str, *extra: str) -> list[str]:
    """Headless chromium that draws WebGL on the CPU (SwiftShader): no GPU, no sandbox (root in CI)."""
    return [
        chromium,
        "--headless",
        "--no-sandbox",
        "--disable-gpu-sandbox",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--no-first-run",
        "--disable-extensions",
        *extra,
    ]


def open_time_ms(chromium: str, html: Path, timeout_s: float = 120.0) -> tuple[float, float]:
    """(ms from navigation to the drawn plot as the page saw it, ms from starting the browser to
    that console line). The browser is ended once the line is seen."""
    command = ["--enable-logging=stderr", "--v=0", "--remote-debugging-port=0", html.resolve().as_uri()]
    with tempfile.TemporaryDirectory() as profile:
        start = time.perf_counter()
        browser = subprocess.Popen(
            chromium_command(chromium, f"--user-data-dir={profile}", *command), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        timer = threading.Timer(timeout_s, browser.kill)
        timer.start()
        try:
            for line in browser.stderr:
                found = RENDERED.search(line)
                if found:
                    return float(found.group(1)), (time.perf_counter() - start) * 1000
        finally:
            timer.cancel()
            browser.kill()
            browser.wait()
    raise RuntimeError(f"{html}: the page never drew within {timeout_s:.0f} s (chromium exit {browser.returncode})")


def floor_page(path: Path) -> Path:
    """A one-point 3D plot: what the browser needs for plotly.js and a WebGL context alone."""
    from ..tools.view import _go, figure_html

    go = _go()
    path.write_text(figure_html(go.Figure(go.Scatter3d(x=[0, 1], y=[0, 1], z=[0, 1])), post_script=TIMING_SCRIPT))
    return path


def synthetic_map(num_keyframes: int, num_points: int, seed: int = 0, offset=(0.0, 0.0, 0.0)):
    """A map of the given size for timing: keyframes on a ring looking inwards, random points,
    around ``offset`` (a UTM-like origin)."""
    from ..geometry import Camera, pose_matrix
    from ..map import Map

    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, num_keyframes, endpoint=False)
    poses = []
    for a in angles:
        centre = np.array([10 * np.cos(a), 10 * np.sin(a), 0.0])
        z = -centre / np.linalg.norm(centre)
        centre = centre + offset
        y = np.array([0.0, 0.0, -1.0])
        x = np.cross(y, z)
        poses.append(pose_matrix(np.stack([x, y, z], 1), centre))
    per_point = rng.integers(2, 6, num_points)
    obs_point = np.repeat(np.arange(num_points), per_point)
    obs_keyframe = rng.integers(0, num_keyframes, len(obs_point))
    return Map.from_observations(
        keyframe_names=[f"frame{k:05d}.png" for k in range(num_keyframes)],
        cameras=[Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))],
        keyframe_camera=np.zeros(num_keyframes, dtype=np.int32),
        keyframe_world_from_camera=np.stack(poses),
        points_xyz=rng.normal(0, 3, (num_points, 3)) + offset,
        points_descriptor=rng.integers(0, 256, (num_points, 128), dtype=np.uint8),
        obs_keyframe=obs_keyframe,
        obs_point=obs_point,
        obs_xy=rng.uniform(0, 480, (len(obs_point), 2)).astype(np.float32),
    )


def synthetic_records(map, count: int, seed: int = 1) -> list[dict]:
    """Replay-like records near the map's keyframes, with truth and errors (one in ten failed)."""
    from ..formats.poses import make_record
    from ..localize.records import with_truth

    rng = np.random.default_rng(seed)
    poses = np.asarray(map.arrays["keyframe_world_from_camera"])
    records = []
    for i in range(count):
        truth = poses[i % len(poses)].copy()
        estimate = truth.copy()
        estimate[:3, 3] += rng.normal(0, 0.05, 3)
        ok = i % 10 != 9
        result = {"success": ok, "world_from_camera": estimate.tolist(), "num_inliers": 100, "path": "places"} if ok else {"success": False}
        records.append(with_truth(make_record(i, f"query{i:05d}.png", 0.0, 0.0, 0, result, {}), truth))
    return records


def run_view_bench(args) -> int:
    from ..formats.poses import encode
    from ..tools.view import write_map_view
    from .options import refuse_ignored

    refuse_ignored(args, "view")
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        if args.map:
            map_path, source = Path(args.map), args.map
        else:
            map_path, source = work / "map", f"synthetic: {args.keyframes} keyframes, {args.points} points"
            synthetic_map(args.keyframes, args.points).save(map_path)
        from ..map import Map

        records_path = work / "poses.jsonl"
        records_path.write_bytes(b"".join(encode(r) for r in synthetic_records(Map.load(map_path), args.records)))
        writes = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            shown = write_map_view(map_path, work / "view.html", [records_path], None, args.max_points, post_script=TIMING_SCRIPT)
            writes.append((time.perf_counter() - start) * 1000)
        report = {
            "map": source,
            "keyframes": shown["keyframes"],
            "points": shown["points"],
            "points_shown": shown["points_shown"],
            "records": args.records,
            "bytes": shown["bytes"],
            "write_ms_p50": round(statistics.median(writes), 1),
        }
        chromium = find_chromium()
        if chromium is None:
            report["open"] = "no chromium on PATH (apt-get install chromium)"
        else:
            floor = floor_page(work / "floor.html")
            opens, floors = [], []
            for _ in range(args.repeat):  # interleaved, so both see the same load
                opens.append(open_time_ms(chromium, work / "view.html"))
                floors.append(open_time_ms(chromium, floor))
            report["open_drawn_ms_p50"] = round(statistics.median(o[0] for o in opens), 1)
            report["open_from_browser_start_ms_p50"] = round(statistics.median(o[1] for o in opens), 1)
            # The same for a one-point 3D plot: plotly.js and the WebGL context (SwiftShader on a
            # machine without a GPU), so the view's own cost is the difference.
            report["floor_drawn_ms_p50"] = round(statistics.median(o[0] for o in floors), 1)
            report["floor_from_browser_start_ms_p50"] = round(statistics.median(o[1] for o in floors), 1)
            report["browser"] = subprocess.run([chromium, "--version"], capture_output=True, text=True).stdout.strip()
    import os

    from ..machine import machine_description

    report["machine"] = machine_description()
    report["load_average"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(report, indent=2))
    return 0


def add_parsers(verbs) -> None:
    p = verbs.add_parser("view", help="time writing the map view and opening it in headless chromium")
    p.add_argument("--map", default=None, help="a hierloc map (default: a synthetic one of --keyframes and --points)")
    p.add_argument("--keyframes", type=int, default=500, help="synthetic map: keyframes (default 500)")
    p.add_argument("--points", type=int, default=40_000, help="synthetic map: points (default 40000)")
    p.add_argument("--records", type=int, default=500, help="pose records drawn on it (default 500)")
    p.add_argument("--max-points", type=int, default=50_000, help="as hierloc map view --max-points")
    p.add_argument("--repeat", type=int, default=3, help="tries of each timing (median)")
    p.set_defaults(func=run_view_bench)
