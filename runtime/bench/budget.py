"""``hierloc-bench concurrency | budget``: the frame budget, measured on this device.

* ``concurrency``: SIFT then the network (one after the other) vs the network in a thread beside
  SIFT, for several thread splits, interleaved frame by frame; the latency saved as a share of
  the network's time.
* ``calibrate``: the operator's ``hierloc calibrate`` (:mod:`hierloc.tools.calibrate`), also here.
* ``budget``: the governor holding budgets (default: the unconstrained p50 and 75 % and 50 % of
  it, from a pilot pass; ``--fractions``: other shares), all budgets and the unconstrained run
  interleaved frame by frame; per budget the share of frames over it after a warm-up, the recall
  (``--recall-at``: at more thresholds) and median error kept, the settings chosen over time, and a
  PNG plot when matplotlib is installed. ``--stream``: every run tracks the queries as a camera
  stream (tracked frames apart in the report, and the tracking rungs the governor chose);
  ``--device``: the device cost model the governed runs plan with. Before each run's frame the other
  runs' background retrieval checks are waited for (outside every frame's clock): a robot runs one
  localizer, and another run's network beside this one's frame is the benchmark's load, not the
  robot's; each run's own check still runs beside its own next frames. ``--rate HZ``: each run is a
  camera at that rate (:class:`Pacer`), so a stream's background check runs between its frames as it
  does on a robot, not into the next frame; without it the frames run back to back.

Every report starts with the machine description and the load average (the machine is shared).
"""

from __future__ import annotations

import itertools
import sys
import time
from pathlib import Path

import numpy as np

from ..tools import calibrate
from ..tools.calibrate import data_arguments, emit_report, load_inputs, percentile, report_header

WARM_UP_FRAMES = 20
RUNNING = 21  # frames of the unconstrained run whose median sets the default (relative) budgets


def add_parsers(verbs) -> None:
    p = verbs.add_parser("concurrency", help="latency saved by running the network beside the local features")
    data_arguments(p, gt=False)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--out", default=None)
    p.set_defaults(func=cmd_concurrency)

    # the operator's tool (`hierloc calibrate`), here too for the benchmark scripts that call it so
    calibrate.add_arguments(verbs.add_parser("calibrate", help="= hierloc calibrate: write this device's cost model as a profile"))

    p = verbs.add_parser("budget", help="the governor holding frame budgets: share over budget, recall kept")
    data_arguments(p, gt=True)
    p.add_argument(
        "--budgets", type=float, nargs="+", default=None, help="budgets in ms (default: the unconstrained p50, 75 %% and 50 %% of it)"
    )
    p.add_argument(
        "--fractions",
        type=float,
        nargs="+",
        default=None,
        help="budgets as shares of the unconstrained run's p50 (default: 1 0.75 0.5)",
    )
    p.add_argument("--frames", type=int, default=0, help="frames (the query list cycled to reach it; 0: the list once)")
    p.add_argument(
        "--stream",
        action="store_true",
        help="every run tracks the queries as one camera's stream (hierloc.stream.tracking; the order given, stamped as replay --stream)",
    )
    p.add_argument("--device", default=None, help="device cost model the governed runs plan with (default: the profile's governor.device)")
    p.add_argument(
        "--rate",
        type=float,
        default=0.0,
        help="each run's frames start at this camera rate (Hz), the runs phase-shifted within a period (0: back to back)",
    )
    p.add_argument("--recall-at", type=float, nargs="+", default=None, help="also the recall at these thresholds (map units)")
    p.add_argument("--plot", default=None, help="PNG path (default: beside --out, or budget.png)")
    p.add_argument("--out", default=None)
    p.set_defaults(func=cmd_budget)


# --- concurrency ---------------------------------------------------------------------------
def cmd_concurrency(args) -> int:
    import cv2

    from ..features import make_extractor
    from ..localize.retrieval import RetrievalPrior
    from .options import refuse_ignored

    refuse_ignored(args, "concurrency")  # its data arguments are budget's: --gt and --threshold score nothing here
    profile, built, queries, _, images = load_inputs(args)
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
                "front_ms_p95": percentile([v[0] for v in values], 95),
                "saved_ms_vs_sequential_2_2": round(seq_total - total, 2),
                "saved_share_of_network": round((seq_total - total) / seq_net, 3) if seq_net > 0 else None,
            }
        )
    report = {
        **report_header(),
        "map": args.map,
        "frames": len(names) * 2,
        "sequential_2_2": {"features_ms_p50": round(seq_sift, 2), "network_ms_p50": round(seq_net, 2)},
        "runs": rows,
    }
    return emit_report(report, args.out)


# --- budget --------------------------------------------------------------------------------
class Pacer:
    """Frame ``f`` of the run at position ``p`` (of ``runs``) starts no earlier than ``start + (f + p / runs) /
    rate``: each run is a camera at ``rate`` Hz, the runs phase-shifted by ``1 / (rate * runs)`` so that
    one run's background work (a stream's retrieval check, launched when a frame's pose is out) has its own
    camera's gap and is not the next run's load. A frame due while the one before it still runs starts at
    once (every frame is measured, none dropped) and is counted late. ``rate`` 0: back to back."""

    def __init__(self, rate: float, runs: int, clock=time.perf_counter, sleep=time.sleep):
        self.period = 1.0 / rate if rate > 0 else 0.0
        self.runs, self.clock, self.sleep = int(runs), clock, sleep
        self.start = None
        self.frames = self.late = 0

    def wait(self, frame: int, position: int = 0) -> None:
        if not self.period:
            return
        now = self.clock()
        if self.start is None:
            self.start = now
        due = self.start + (frame + position / self.runs) * self.period
        self.frames += 1
        if due > now:
            self.sleep(due - now)
        elif frame or position:  # the first frame defines the clock
            self.late += int(now - due > 0.001)  # a millisecond behind is on time (the sleep's own jitter)

    @property
    def late_share(self) -> float | None:
        return round(self.late / self.frames, 4) if self.period and self.frames else None


def _budget_runner(localizer, stream: bool):
    """``localize(image, camera, f, name)`` of one run: the localizer alone, or a stream's tracker
    around it (the queries as a camera's frames, stamped as ``replay --stream`` stamps them)."""
    if not stream:
        return localizer, lambda image, camera, f, name: localizer.localize(image, camera)
    from ..stream.tracking import Tracker, stream_stamp

    tracker = Tracker(localizer)
    interval = float(localizer.profile.stream.frame_interval_s)
    return tracker, lambda image, camera, f, name: tracker.localize(image, camera, stamp=stream_stamp(name, f, interval))


def _budget_record(result, localizer, error, budget) -> dict:
    governor = localizer.governor
    rung = governor.tracking_rung if governor is not None else None
    return {
        "total": result.timings["total"],
        "error": error,
        "setting": result.setting,
        "reason": result.reason,
        "budget": budget,
        "tracked": result.prior_used == "tracking",
        "background": result.prior_used == "background",
        "flow": result.path == "flow",  # a tracked frame whose pose came from the optical flow (hierloc.stream.flow)
        "rung": None if rung is None else [rung.max_keypoints, rung.resize_max, rung.search_radius_px, rung.kind],
    }


def _check_budget_arguments(args) -> tuple:
    """(shares, fixed budgets): ``--fractions`` and ``--budgets`` exclude each other; each > 0."""
    if args.budgets and args.fractions:
        raise ValueError("--budgets and --fractions exclude each other (fixed ms, or shares of the unconstrained p50)")
    for flag, values in (("--budgets", args.budgets), ("--fractions", args.fractions), ("--recall-at", args.recall_at)):
        if values and not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"{flag} must be > 0, got {values}")
    if args.budgets:
        return None, list(args.budgets)
    return tuple(args.fractions or (1.0, 0.75, 0.5)), None


def cmd_budget(args) -> int:
    from ..geometry import pose_error
    from ..localize.governor import budget_profile
    from ..localize.localizer import Localizer
    from ..threads import configure_threads

    fractions, budgets = _check_budget_arguments(args)
    if not (np.isfinite(args.rate) and args.rate >= 0):
        raise ValueError(f"--rate must be >= 0 (Hz; 0: back to back), got {args.rate}")
    profile, built, queries, gt, images = load_inputs(args)
    profile = budget_profile(profile.replace(governor={"enabled": False}), None, args.device)
    if args.stream:
        configure_threads(profile, stream=True)  # the policy of a process that tracks a stream, once
    sequence = list(queries)
    if args.frames:
        sequence = [queries[i % len(queries)] for i in range(args.frames)]
    free = Localizer(built, profile)
    if free.prior_source is None:
        raise ValueError("budget needs the retrieval prior (a map with keyframe descriptors and a model)")
    free_runner, free_localize = _budget_runner(free, args.stream)
    # Default budgets: shares of the unconstrained p50 *now* (the median of its last RUNNING frames,
    # interleaved with the governed runs, seeded by a pilot), so that a shared machine's load
    # swings move the budget and the pipeline alike; --budgets: fixed milliseconds.
    pilot_pacer = Pacer(args.rate, 1)  # the pilot's frames at the same camera rate
    pilot = []
    for f, (n, c) in enumerate(sequence[: WARM_UP_FRAMES + 5]):
        pilot_pacer.wait(f)
        pilot.append(free_localize(images[n], c, f, n).timings["total"])
    if args.stream:
        free_runner.reset()  # the measured stream starts at its first frame, as the governed ones
    pilot_p50 = float(np.median(pilot[5:]))
    budgets = budgets or [round(f * pilot_p50, 1) for f in fractions]
    recent = list(pilot[-RUNNING:])
    runs = [("unconstrained", None, free, free_runner, free_localize)]
    for i, b in enumerate(budgets):
        governed = Localizer(built, profile.replace(governor={"enabled": True, "frame_budget_ms": float(b)}))
        runs.append((f"{fractions[i]:.0%} of p50" if fractions else f"{b:g} ms", i, governed, *_budget_runner(governed, args.stream)))
    records = {run[0]: [] for run in runs}
    pacer = Pacer(args.rate, len(runs))
    started = time.perf_counter()
    for f, (qname, camera) in enumerate(sequence):
        now_p50 = float(np.median(recent))
        for k in range(len(runs)):
            label, index, localizer, runner, localize = runs[(f + k) % len(runs)]
            skipped, weak = getattr(runner, "second_passes_skipped", 0), getattr(runner, "weak_guided_kept", 0)
            budget = None
            if index is not None:
                budget = fractions[index] * now_p50 if fractions else budgets[index]
                localizer.governor.budget_ms = budget
            for other in runs:  # another stream's background network is not this one's load (a robot runs one)
                if other[3] is not runner and getattr(other[3], "check", None) is not None:
                    other[3].check.settle()
            pacer.wait(f, k)
            result = localize(images[qname], camera, f, qname)
            error = pose_error(result.world_from_camera, gt[qname])[0] if result.success and qname in gt else None
            records[label].append(_budget_record(result, localizer, error, budget))
            records[label][-1]["second_pass_skipped"] = getattr(runner, "second_passes_skipped", 0) > skipped
            records[label][-1]["weak_guided_kept"] = getattr(runner, "weak_guided_kept", 0) > weak  # stream.budget_min_inliers
            if index is None:
                recent = (recent + [result.timings["total"]])[-RUNNING:]
        if (f + 1) % 20 == 0:
            print(f"budget: frame {f + 1}/{len(sequence)} ({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    checks = {}  # a stream's background checks per run: what decided each (stream.check_first)
    for label, _, _, runner, _ in runs:
        check = getattr(runner, "check", None)
        if check is not None:
            checks[label] = check.counts()
        runner.close()
    thresholds = [float(args.threshold), *(args.recall_at or [])]
    report = {
        **report_header(),
        "map": args.map,
        "mode": "stream" if args.stream else "per_frame",
        "device": profile.governor.device or None,
        "threshold": float(args.threshold),
        "warm_up_frames": WARM_UP_FRAMES,
        "rate_hz": float(args.rate) or None,  # None: back to back
        "late_start_share": pacer.late_share,  # frames that started after their camera time (the runs outran the period)
        "pilot_unconstrained_p50_ms": pilot_p50,
        "budgets": (
            f"shares {list(fractions)} of the unconstrained run's running p50 (last {RUNNING} frames)"
            if fractions
            else f"fixed {budgets} ms"
        ),
        "runs": [
            {**_budget_summary(label, records[label], thresholds, records["unconstrained"]), "background_checks": checks.get(label)}
            for label, *_ in runs
        ],
        "setting_keys": list(next(iter(records.values()))[0]["setting"].keys()),
        "per_frame": {
            label: [
                [round(r["total"], 2), r["budget"] and round(r["budget"], 2), list(r["setting"].values()), r["tracked"], r["rung"]]
                for r in rows
            ]
            for label, rows in records.items()
        },
    }
    plot = args.plot or (str(Path(args.out).with_suffix(".png")) if args.out else "budget.png")
    report["plot"] = _plot(records, [run[:3] for run in runs], plot)
    return emit_report(report, args.out)


def _budget_summary(label: str, rows: list, thresholds: list, free_rows: list) -> dict:
    """One run's line of the budget report: frame time, the share over its budget (after the
    warm-up, and of every frame; a stream's tracked and other frames apart), recall at each
    threshold and kept against the unconstrained run, the settings and tracking rungs used."""

    def recall(of, threshold):
        return sum(r["error"] is not None and r["error"] <= threshold for r in of) / len(of) if of else 0.0

    def over(of):
        return round(sum(r["total"] > r["budget"] for r in of) / len(of), 4) if of else None

    after = rows[WARM_UP_FRAMES:] if len(rows) > WARM_UP_FRAMES else rows
    governed = rows[0]["budget"] is not None
    errors = [r["error"] for r in rows if r["error"] is not None]
    knobs = [tuple(r["setting"].values()) for r in rows]
    rungs = [tuple(r["rung"]) for r in rows if r["rung"] is not None]
    free_recall = recall(free_rows, thresholds[0])
    return {
        "run": label,
        "budget_ms_median": float(np.median([r["budget"] for r in rows])) if governed else None,
        "frames": len(rows),
        "total_ms_p50": percentile([r["total"] for r in rows]),
        "total_ms_p95": percentile([r["total"] for r in rows], 95),
        "over_budget_fraction_after_warm_up": over(after) if governed else None,
        "over_budget_fraction": over(rows) if governed else None,
        "over_budget_fraction_tracked": over([r for r in rows if r["tracked"]]) if governed else None,
        "over_budget_fraction_not_tracked": over([r for r in rows if not r["tracked"]]) if governed else None,
        "tracked_share": round(sum(r["tracked"] for r in rows) / len(rows), 4),
        # a stream's relocalizations with the network off the critical path (prior_used background)
        "background_share": round(sum(r["background"] for r in rows) / len(rows), 4),
        # a stream's flow frames (the flow rung's pose, no features) and the share of them over the budget
        "flow_share": round(sum(r["flow"] for r in rows) / len(rows), 4),
        "over_budget_fraction_flow": over([r for r in rows if r["flow"]]) if governed else None,
        # a stream's tracked frames whose second guided pass did not fit the budget (the first pass's pose stands)
        "second_pass_skipped_share": round(sum(r.get("second_pass_skipped", False) for r in rows) / len(rows), 4),
        "weak_guided_kept_share": round(sum(r.get("weak_guided_kept", False) for r in rows) / len(rows), 4),
        "recall": round(recall(rows, thresholds[0]), 4),
        "recall_at": {f"{t:g}": round(recall(rows, t), 4) for t in thresholds},
        "recall_kept": round(recall(rows, thresholds[0]) / free_recall, 3) if free_recall else None,
        "median_error": percentile(errors),
        "deadline_stops": sum("deadline" in r["reason"] for r in rows),
        "setting_changes": int(sum(a != b for a, b in itertools.pairwise(knobs))),
        "settings_used": {str(list(k)): knobs.count(k) for k in sorted(set(knobs))},
        "tracking_rungs_used": {str(list(k)): rungs.count(k) for k in sorted(set(rungs))},
    }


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
