"""``hierloc-bench concurrency | calibrate | budget``: the frame budget, measured on this device.

* ``concurrency``: SIFT then the network (one after the other) vs the network in a thread beside
  SIFT, for several thread splits, interleaved frame by frame; the latency saved as a share of
  the network's time.
* ``calibrate``: every query under every setting of a grid (interleaved: each frame runs all
  settings, in a rotating order), per-stage costs fitted as functions of the knobs (SIFT vs
  working pixels and keypoints, matching vs keypoints x place points per ε, PnP vs matches x
  RANSAC iterations) and the recall of each setting; written as the ``device`` section of a
  profile (``--out profiles/NAME.yaml``), checked by loading it back.
* ``budget``: the governor holding budgets (default: the unconstrained p50 and 75 % and 50 % of
  it, from a pilot pass), all budgets and the unconstrained run interleaved frame by frame; per
  budget the share of frames over it after a warm-up, the recall and median error kept, the
  settings chosen over time, and a PNG plot when matplotlib is installed.

Every report starts with the machine description and the load average (the machine is shared).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..config import GovernorSetting
from ..places import Trial
from ..threads import configure_threads

#: The calibration grid: (N, ε, resize_max, max_keypoints, max_places, pose_iterations[, prior_overlap]).
#: The paper's Table 5 rows (N and ε at 640 px), each other knob alone, and cheap combinations.
DEFAULT_GRID = (
    (10, 3.0, 640, 2000, 0, 10000),
    (5, 3.0, 640, 2000, 0, 10000),
    (20, 3.0, 640, 2000, 0, 10000),
    (10, 0.5, 640, 2000, 0, 10000),
    (10, 9.0, 640, 2000, 0, 10000),
    (10, 3.0, 640, 1000, 0, 10000),
    (10, 3.0, 480, 2000, 0, 10000),
    (10, 3.0, 320, 2000, 0, 10000),
    (10, 3.0, 640, 2000, 1, 10000),
    (10, 3.0, 640, 2000, 0, 1000),
    (5, 9.0, 480, 1000, 1, 1000),
    (5, 9.0, 320, 1000, 1, 1000),
    (5, 9.0, 240, 500, 1, 500),
    # stream overlap: the network beside the whole frame, the previous frame's prior
    (10, 3.0, 320, 2000, 0, 10000, True),
    (5, 9.0, 240, 500, 1, 500, True),
)
WARM_UP_FRAMES = 20
RUNNING = 21  # frames of the unconstrained run whose median sets the default (relative) budgets


#: column of each Trial field in the calibration log
TRIAL = {name: i for i, name in enumerate(Trial._fields)}


def add_parsers(verbs) -> None:
    p = verbs.add_parser("concurrency", help="latency saved by running the network beside the local features")
    _data_args(p, gt=False)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--out", default=None)
    p.set_defaults(func=cmd_concurrency)

    p = verbs.add_parser("calibrate", help="measure the per-stage cost model and per-setting recall; write a device profile")
    _data_args(p, gt=False)
    p.add_argument("--out", required=True, help="profile YAML to write (e.g. profiles/x86-2core.yaml)")
    p.add_argument("--name", default=None, help="profile and device name (default: the file's stem)")
    p.add_argument("--frames", type=int, default=60, help="queries used, evenly spaced (0: all)")
    p.add_argument("--report", default=None, help="also write the calibration report (JSON) here")
    p.set_defaults(func=cmd_calibrate)

    p = verbs.add_parser("budget", help="the governor holding frame budgets: share over budget, recall kept")
    _data_args(p, gt=True)
    p.add_argument(
        "--budgets", type=float, nargs="+", default=None, help="budgets in ms (default: the unconstrained p50, 75 %% and 50 %% of it)"
    )
    p.add_argument("--frames", type=int, default=0, help="frames (the query list cycled to reach it; 0: the list once)")
    p.add_argument("--plot", default=None, help="PNG path (default: beside --out, or budget.png)")
    p.add_argument("--out", default=None)
    p.set_defaults(func=cmd_budget)


def _data_args(p, gt: bool) -> None:
    p.add_argument("--map", required=True)
    p.add_argument("--images", required=True)
    p.add_argument("--queries", required=True, help="queries_with_intrinsics.txt")
    p.add_argument("--gt", required=gt, default=None, help="queries_gt.txt")
    p.add_argument("--threshold", type=float, default=0.25, help="recall threshold (map units; 0.002 for templering)")
    p.add_argument("--profile", default="default")


def _load(args):
    from ..config import load_profile
    from ..formats.queries import load_dataset_queries, load_queries_gt
    from ..images import read_image
    from ..map import Map

    profile = load_profile(args.profile)
    configure_threads(profile)
    built = Map.load(args.map)
    queries = load_dataset_queries(args.queries)
    gt = load_queries_gt(args.gt) if getattr(args, "gt", None) else None
    images = {name: read_image(Path(args.images) / name) for name, _ in queries}
    return profile, built, queries, gt, images


def _header() -> dict:
    from .machine import machine_description

    return {"machine": machine_description(), "load_average": [round(x, 2) for x in os.getloadavg()]}


def _emit(report: dict, out: str | None) -> int:
    report["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(report, indent=1))
    if out:
        from ..atomic import write_json_atomic

        write_json_atomic(Path(out), report)
    return 0


def _p(values, q=50) -> float | None:
    values = np.asarray(values, dtype=np.float64)
    return round(float(np.percentile(values, q)), 3) if len(values) else None


# --- concurrency ---------------------------------------------------------------------------
def cmd_concurrency(args) -> int:
    import cv2

    from ..features import make_extractor
    from ..retrieval import RetrievalPrior

    profile, built, queries, _, images = _load(args)
    names = [n for n, _ in queries][: args.frames or None]
    cameras = dict(queries)
    sift = make_extractor(profile.features, profile.retrieval)  # the profile's local features (SIFT by default)
    priors = {t: RetrievalPrior(built, profile.replace(retrieval={"threads": t})) for t in (1, 2)}
    from concurrent.futures import ThreadPoolExecutor

    worker = ThreadPoolExecutor(1)
    # (mode, network threads, SIFT threads); OpenCV's default here is 2 (the cores)
    methods = [("sequential", 2, 2), ("sequential", 1, 1), ("concurrent", 1, 1), ("concurrent", 1, 2), ("concurrent", 2, 2)]
    times = {m: [] for m in methods}
    for i, name in enumerate(names * 2):
        image, camera = images[name], cameras[name]
        for k in range(len(methods)):
            method = methods[(i + k) % len(methods)]
            mode, net_threads, sift_threads = method
            cv2.setNumThreads(sift_threads)
            prior = priors[net_threads]
            start = time.perf_counter()
            if mode == "sequential":
                sift(image, camera)
                middle = time.perf_counter()
                prior.prior_frames(image, 10)
                end = time.perf_counter()
                times[method].append(((end - start) * 1e3, (middle - start) * 1e3, (end - middle) * 1e3))
            else:
                pending = worker.submit(prior.prior_frames, image, 10)
                sift(image, camera)
                pending.result()
                end = time.perf_counter()
                times[method].append(((end - start) * 1e3, None, None))
    worker.shutdown()
    cv2.setNumThreads(-1)
    baseline = np.array(times[methods[0]], dtype=np.float64)
    seq_total, seq_sift, seq_net = (float(np.median(baseline[:, j])) for j in range(3))
    rows = []
    for method, values in times.items():
        total = float(np.median([v[0] for v in values]))
        rows.append(
            {
                "mode": method[0],
                "network_threads": method[1],
                "sift_threads": method[2],
                "front_ms_p50": round(total, 2),
                "front_ms_p95": _p([v[0] for v in values], 95),
                "saved_ms_vs_sequential_2_2": round(seq_total - total, 2),
                "saved_share_of_network": round((seq_total - total) / seq_net, 3) if seq_net > 0 else None,
            }
        )
    report = {
        **_header(),
        "map": args.map,
        "frames": len(names) * 2,
        "sequential_2_2": {"features_ms_p50": round(seq_sift, 2), "network_ms_p50": round(seq_net, 2)},
        "runs": rows,
    }
    return _emit(report, args.out)


# --- calibrate -----------------------------------------------------------------------------
def _setting(row) -> GovernorSetting:
    n, e, r, k, places, iterations, *overlap = row
    return GovernorSetting(
        num_prior_frames=n,
        epsilon=e,
        resize_max=r,
        max_keypoints=k,
        max_places=places,
        pose_iterations=iterations,
        prior_overlap=bool(overlap and overlap[0]),
    )


def _fit(columns: list[np.ndarray], y: np.ndarray) -> list[float]:
    """Non-negative median regression: least absolute deviations by iteratively reweighted least
    squares (a busy machine's spikes do not pull it; the governor's tail factor covers them),
    a term with a negative coefficient dropped and the rest refitted."""
    y = np.asarray(y, dtype=np.float64)
    if len(y) == 0:
        return [0.0] * len(columns)
    X = np.column_stack(columns).astype(np.float64)
    active = list(range(X.shape[1]))
    coef = np.zeros(X.shape[1])
    while active:
        A = X[:, active]
        weights = np.ones(len(y))
        for _ in range(30):
            sw = np.sqrt(weights)
            c, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
            weights = 1.0 / np.maximum(np.abs(y - A @ c), 1e-3 * max(float(np.median(np.abs(y))), 1e-9))
        if (c >= 0).all():
            coef[active] = c
            break
        active.pop(int(np.argmin(c)))
    return [round(float(v), 6) for v in coef]


def _working_mpixels(camera, resize_max: int) -> float:
    scale = min(1.0, resize_max / max(camera.width, camera.height))
    return round(camera.width * scale) * round(camera.height * scale) / 1e6


def cmd_calibrate(args) -> int:
    from ..config import DeviceConfig, MatchingCost
    from ..geometry import pose_error
    from ..localizer import Localizer
    from ..profiler import STAGES

    profile, built, queries, gt, images = _load(args)
    profile = profile.replace(governor={"enabled": False})
    out = Path(args.out)
    name = args.name or out.stem
    if args.frames and args.frames < len(queries):
        pick = np.linspace(0, len(queries) - 1, args.frames).round().astype(int)
        queries = [queries[i] for i in sorted(set(pick))]
    grid = [_setting(row) for row in DEFAULT_GRID]
    grid = [s for s in grid if s.max_keypoints <= profile.features.max_keypoints and s.resize_max <= profile.features.resize_max]
    localizer = Localizer(built, profile)
    with_network = localizer.prior_source is not None and profile.localizer.prior == "retrieval"
    if not with_network:
        raise ValueError("calibrate needs the retrieval prior (a map with keyframe descriptors and a model)")
    frames = {i: [] for i in range(len(grid))}  # per setting: (timings, keypoints, mpix, tried, error)
    places = []  # hierloc.places.Trial of every frame: (epsilon, keypoints, points, matches, iterations, match_ms, pnp_ms)
    # One untimed frame per setting first (first-call costs: SIFT pyramid buffers, FLANN).
    for s in grid:
        localizer.localize(images[queries[0][0]], queries[0][1], setting=s)
    started = time.perf_counter()
    for f, (qname, camera) in enumerate(queries):
        for k in range(len(grid)):
            i = (f + k) % len(grid)
            s = grid[i]
            if s.prior_overlap:
                # As in a stream: the previous query's network job runs beside this frame, whose
                # prior frames are the previous query's (untimed call on it first).
                previous_name, previous_camera = queries[f - 1] if f else queries[-1]
                localizer.localize(images[previous_name], previous_camera, setting=s)
            result = localizer.localize(images[qname], camera, setting=s)
            error = None
            if result.success and gt is not None and qname in gt:
                error = pose_error(result.world_from_camera, gt[qname])[0]
            elif result.success and gt is None:
                error = 0.0
            frames[i].append(
                (result.timings, result.num_keypoints, _working_mpixels(camera, s.resize_max), len(result.trials), error)
            )  # PnP attempts (a pooled loop: one)
            places.extend(result.trials)
        print(f"calibrate: frame {f + 1}/{len(queries)} ({time.perf_counter() - started:.0f} s)", file=sys.stderr)

    every = [r for rows in frames.values() for r in rows]
    features_ms = np.array([r[0]["features"] for r in every])
    device = DeviceConfig(
        name=name,
        source=(
            f"hierloc-bench calibrate on {args.map} ({len(queries)} queries x {len(grid)} settings), "
            f"{time.strftime('%Y-%m-%d')}, load average {os.getloadavg()[0]:.1f}"
        ),
        concurrent=bool(profile.localizer.concurrent),
        network_ms=round(float(np.median([r[0]["network"] for r in every])), 3),
        global_search_ms=round(float(np.median([r[0]["global_search"] for r in every])), 3),
        clustering_ms=round(float(np.median([r[0]["clustering"] for r in every])), 3),
    )
    a, b, c = _fit([np.ones(len(every)), np.array([r[2] for r in every]), np.array([r[1] for r in every]) / 1e3], features_ms)
    device.features_base_ms, device.features_per_mpixel_ms, device.features_per_kkeypoint_ms = a, b, c
    log = np.array(places, dtype=np.float64).reshape(-1, len(Trial._fields))
    for epsilon in sorted({s.epsilon for s in grid}):
        rows = log[log[:, TRIAL["epsilon"]] == epsilon]
        base, slope = _fit([np.ones(len(rows)), rows[:, TRIAL["keypoints"]] * rows[:, TRIAL["points"]] / 1e6], rows[:, TRIAL["match_ms"]])
        device.matching.append(MatchingCost(epsilon=epsilon, base_ms=base, per_mpair_ms=slope))
    posed = log[log[:, TRIAL["iterations"]] > 0]
    device.pnp_base_ms, device.pnp_per_mmatch_iteration_ms = _fit(
        [np.ones(len(posed)), posed[:, TRIAL["matches"]] * posed[:, TRIAL["iterations"]] / 1e6], posed[:, TRIAL["pnp_ms"]]
    )
    threshold = float(args.threshold)
    per_setting = []
    for i, s in enumerate(grid):
        rows = frames[i]
        errors = [r[4] for r in rows if r[4] is not None]
        recall = sum(e <= threshold for e in errors) / len(rows) if rows else 0.0
        s.recall = round(float(recall), 4)
        s.keypoints = round(float(np.median([r[1] for r in rows])), 1)
        s.working_mpixels = round(float(np.median([r[2] for r in rows])), 4)
        s.places_tried = round(float(np.mean([r[3] for r in rows])), 3)
        s.total_ms = round(float(np.median([r[0]["total"] for r in rows])), 3)
        per_setting.append(
            {
                "knobs": s.to_knobs().as_dict(),
                "recall": s.recall,
                "localized": sum(r[4] is not None for r in rows),
                "median_error": _p(errors),
                "stages_ms_p50": {st: _p([r[0][st] for r in rows]) for st in STAGES},
            }
        )
    _place_quantities(grid, frames, log)
    device.settings = grid
    report = {
        **_header(),
        "map": args.map,
        "queries": len(queries),
        "threshold": threshold,
        "device": to_dict_device(device),
        "settings": per_setting,
    }
    for entry, s in zip(per_setting, grid):
        from ..governor import CostModel

        entry["model_total_ms"] = round(float(CostModel(device, True, device.concurrent).stages_ms(s).sum()), 3)
        entry["measured_total_ms_p50"] = s.total_ms
    base = args.profile if os.sep not in args.profile else str(Path(args.profile).resolve())
    command = (
        f"hierloc-bench calibrate --map {args.map} --images {args.images} --queries {args.queries}"
        f"{' --gt ' + args.gt if args.gt else ''} --threshold {threshold} --frames {args.frames} --out {args.out}"
    )
    write_device_profile(out, device, base, name, command)
    return _emit(report, args.report)


def write_device_profile(out: Path, device, base: str, name: str, command: str = "") -> None:
    """Write ``device`` as a profile (``base:`` + ``device:``), atomically, and check that it loads
    back through the profile loader to the same table."""
    import yaml

    from ..atomic import write_text_atomic
    from ..config import load_profile, to_dict

    out = Path(out)
    document = {"base": base, "name": name, "device": to_dict_device(device)}
    text = (
        f"# Device profile written by hierloc-bench calibrate ({device.source}).\n"
        + (f"# Regenerate: {command}\n" if command else "")
        + yaml.safe_dump(document, sort_keys=False)
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, text)
    loaded = load_profile(out)
    if to_dict(loaded)["device"] != to_dict_device(device):
        raise ValueError(f"{out}: the written device table does not load back unchanged")


def _place_quantities(grid, frames, log) -> None:
    """Median points per tried place and matches per place, per setting. The place log holds one
    row per place tried, frame after frame in the order cmd_calibrate ran them: rebuild that order."""
    order = []
    num_frames = len(next(iter(frames.values())))
    counters = [0] * len(grid)
    for f in range(num_frames):
        for k in range(len(grid)):
            i = (f + k) % len(grid)
            order.append((i, frames[i][counters[i]][3]))
            counters[i] += 1
    rows_of = {i: [] for i in range(len(grid))}
    position = 0
    for i, tried in order:
        rows_of[i].extend(range(position, position + int(tried)))
        position += int(tried)
    for i, s in enumerate(grid):
        rows = log[rows_of[i]] if rows_of[i] and position == len(log) else np.zeros((0, len(Trial._fields)))
        s.place_points = round(float(np.median(rows[:, TRIAL["points"]])), 1) if len(rows) else 0.0
        s.matches = round(float(np.median(rows[:, TRIAL["matches"]])), 1) if len(rows) else 0.0
        posed = rows[rows[:, TRIAL["iterations"]] > 0] if len(rows) else rows
        s.pose_iterations_run = round(float(np.median(posed[:, TRIAL["iterations"]])), 1) if len(posed) else 0.0


def to_dict_device(device) -> dict:
    import dataclasses

    return dataclasses.asdict(device)


# --- budget --------------------------------------------------------------------------------
def cmd_budget(args) -> int:
    from ..geometry import pose_error
    from ..localizer import Localizer

    profile, built, queries, gt, images = _load(args)
    profile = profile.replace(governor={"enabled": False})
    sequence = list(queries)
    if args.frames:
        sequence = [queries[i % len(queries)] for i in range(args.frames)]
    free = Localizer(built, profile)
    if free.prior_source is None:
        raise ValueError("budget needs the retrieval prior (a map with keyframe descriptors and a model)")
    # Default budgets: shares of the unconstrained p50 *now* (the median of its last RUNNING frames,
    # interleaved with the governed runs, seeded by a pilot), so that a shared machine's load
    # swings move the budget and the pipeline alike; --budgets: fixed milliseconds.
    fractions = None if args.budgets else (1.0, 0.75, 0.5)
    pilot = [free.localize(images[n], c).timings["total"] for n, c in sequence[: WARM_UP_FRAMES + 5]]
    pilot_p50 = float(np.median(pilot[5:]))
    budgets = list(args.budgets) if args.budgets else [round(f * pilot_p50, 1) for f in fractions]
    recent = list(pilot[-RUNNING:])
    runs = [("unconstrained", None, free)]
    for i, b in enumerate(budgets):
        governed = Localizer(built, profile.replace(governor={"enabled": True, "frame_budget_ms": float(b)}))
        runs.append((f"{fractions[i]:.0%} of p50" if fractions else f"{b:g} ms", i, governed))
    records = {label: [] for label, _, _ in runs}
    started = time.perf_counter()
    for f, (qname, camera) in enumerate(sequence):
        now_p50 = float(np.median(recent))
        for k in range(len(runs)):
            label, index, localizer = runs[(f + k) % len(runs)]
            budget = None
            if index is not None:
                budget = fractions[index] * now_p50 if fractions else budgets[index]
                localizer.governor.budget_ms = budget
            result = localizer.localize(images[qname], camera)
            error = pose_error(result.world_from_camera, gt[qname])[0] if result.success and qname in gt else None
            records[label].append(
                {"total": result.timings["total"], "error": error, "setting": result.setting, "reason": result.reason, "budget": budget}
            )
            if index is None:
                recent = (recent + [result.timings["total"]])[-RUNNING:]
        if (f + 1) % 20 == 0:
            print(f"budget: frame {f + 1}/{len(sequence)} ({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    threshold = float(args.threshold)
    summary = []
    free_recall = None
    for label, budget, localizer in runs:
        rows = records[label]
        after = rows[WARM_UP_FRAMES:] if len(rows) > WARM_UP_FRAMES else rows
        errors = [r["error"] for r in rows if r["error"] is not None]
        recall = sum(e <= threshold for e in errors) / len(rows)
        if budget is None:
            free_recall = recall
        knobs = [tuple(r["setting"].values()) for r in rows]
        budget = None if budget is None else float(np.median([r["budget"] for r in rows]))
        entry = {
            "run": label,
            "budget_ms_median": budget,
            "frames": len(rows),
            "total_ms_p50": _p([r["total"] for r in rows]),
            "total_ms_p95": _p([r["total"] for r in rows], 95),
            "over_budget_fraction_after_warm_up": (round(sum(r["total"] > r["budget"] for r in after) / len(after), 4) if budget else None),
            "recall": round(recall, 4),
            "recall_kept": round(recall / free_recall, 3) if free_recall else None,
            "median_error": _p(errors),
            "deadline_stops": sum("deadline" in r["reason"] for r in rows),
            "setting_changes": int(sum(a != b for a, b in itertools.pairwise(knobs))),
            "settings_used": {str(list(k)): knobs.count(k) for k in sorted(set(knobs))},
        }
        summary.append(entry)
    for _, _, localizer in runs:
        localizer.close()
    report = {
        **_header(),
        "map": args.map,
        "threshold": threshold,
        "warm_up_frames": WARM_UP_FRAMES,
        "pilot_unconstrained_p50_ms": pilot_p50,
        "budgets": (
            f"shares {list(fractions)} of the unconstrained run's running p50 (last {RUNNING} frames)"
            if fractions
            else f"fixed {budgets} ms"
        ),
        "runs": summary,
        "setting_keys": list(next(iter(records.values()))[0]["setting"].keys()),
        "per_frame": {
            label: [[round(r["total"], 2), r["budget"] and round(r["budget"], 2), list(r["setting"].values())] for r in rows]
            for label, rows in records.items()
        },
    }
    plot = args.plot or (str(Path(args.out).with_suffix(".png")) if args.out else "budget.png")
    report["plot"] = _plot(records, runs, plot)
    return _emit(report, args.out)


def _plot(records, runs, path: str) -> str:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        message = "matplotlib is not installed: no plot (pip install matplotlib)"
        print(f"budget: {message}", file=sys.stderr)
        return message
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(11, 7), sharex=True, height_ratios=[3, 2])
    for label, index, _ in runs:
        rows = records[label]
        (line,) = top.plot([r["total"] for r in rows], lw=0.8, label=label)
        if index is not None:
            top.plot([r["budget"] for r in rows], color=line.get_color(), ls="--", lw=1)
            bottom.step(
                range(len(rows)),
                [r["setting"]["resize_max"] for r in rows],
                where="post",
                color=line.get_color(),
                label=f"{label}: resize_max",
            )
    top.set_ylabel("frame time (ms)")
    top.legend(fontsize=8)
    top.set_title("frame time per frame against the budget (dashed); settings below")
    bottom.set_ylabel("query resolution (px)")
    bottom.set_xlabel("frame")
    bottom.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
