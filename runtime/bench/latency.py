"""``hierloc-bench latency DATASET``: what a frame costs against the cost of its own features (issue 31).

In one process, on the dataset's queries in time order:

* **a plain SIFT reference**: OpenCV SIFT, 2,000 features, 2 threads, OpenCV's defaults, on the
  same frames at the working resolution (``features.resize_max``), nothing else; timed before the
  runs, after them, interleaved with each run, and once with the profile's
  ``features.contrast_threshold`` (the pipeline's keypoint count: OpenCV's default 0.04 finds far
  fewer on indoor frames);
* **per frame**: each query localized by a :class:`~hierloc.localize.localizer.Localizer` with the profile's
  prior (the network on every frame); then **stream**: the same frames through a
  :class:`~hierloc.stream.tracking.Tracker` (tracked frames skip the network); with ``--tracking-rung KP:PX``
  a second stream run with that tracking rung (``stream.max_keypoints`` / ``stream.resize_max``,
  e.g. ``0:0``: tracked frames at the full setting) beside the profile's; each run with the thread
  policy its program sets once (:func:`hierloc.threads.configure_threads`), the plain SIFT timed
  frame by frame beside it (its ratios use that p50: the same load);
* per run: p50/p95 of every profiler stage (over the frames where it ran, with that share) and of
  the total, the stream's split into tracked and relocalized frames, the matching trials (2D-3D
  matching per place: ms, points, ms per 1,000 points), recall at the dataset's thresholds;
* the ratios: each run's total p50 and p95 over the SIFT reference's p50 (the issue's goals:
  stream <= 1.3x / 1.8x, per frame p50 <= 1.8x);
* this machine's one-thread sgemm rate (2000 x 128 @ 128 x 4000 float32, the size of exact
  matching against a 4,000-point place), which says how fast "exact" can be here.

JSON on stdout (``--out`` writes it too) with the machine and its load averages.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ..log import Progress, get_logger

log = get_logger("bench.latency")

SIFT_FEATURES = 2000
SIFT_THREADS = 2


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def _p(values, q: float) -> float | None:
    values = np.asarray(values, dtype=np.float64)
    return round(float(np.percentile(values, q)), 2) if len(values) else None


def sgemm_gflops(repeats: int = 7, queries: int = 2000, points: int = 4000, dim: int = 128) -> dict:
    """One-thread float32 matmul rate (median of ``repeats``), the exact matcher's product."""
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    a = rng.random((queries, dim), dtype=np.float32)
    b = rng.random((points, dim), dtype=np.float32)
    out = np.empty((queries, points), dtype=np.float32)
    times = []
    with threadpool_limits(1, user_api="blas"):
        np.matmul(a, b.T, out=out)
        for _ in range(repeats):
            started = time.perf_counter()
            np.matmul(a, b.T, out=out)
            times.append(time.perf_counter() - started)
    seconds = float(np.median(times))
    return {
        "shape": [queries, dim, points],
        "ms": round(seconds * 1e3, 2),
        "gflops": round(2.0 * queries * points * dim / seconds / 1e9, 2),
    }


class SiftReference:
    """Plain OpenCV SIFT (``SIFT_FEATURES``, ``SIFT_THREADS`` threads, OpenCV's other defaults;
    ``contrast_threshold`` given: the profile's) on a frame at the working size; the process's
    OpenCV thread count is put back after each call."""

    def __init__(self, resize_max: int, contrast_threshold: float | None = None):
        import cv2

        self.resize_max = int(resize_max)
        extra = {} if contrast_threshold is None else {"contrastThreshold": float(contrast_threshold)}
        self.sift = cv2.SIFT_create(nfeatures=SIFT_FEATURES, **extra)
        self.times: list[float] = []
        self.keypoints: list[int] = []

    def __call__(self, image: np.ndarray) -> None:
        import cv2

        from ..features.base import working_size
        from ..images import to_grayscale

        previous = cv2.getNumThreads()
        cv2.setNumThreads(SIFT_THREADS)
        try:
            started = time.perf_counter()
            gray = to_grayscale(image)
            height, width = gray.shape
            scale = min(1.0, self.resize_max / max(width, height))
            small = gray if scale >= 1.0 else cv2.resize(gray, working_size(width, height, scale), interpolation=cv2.INTER_AREA)
            found, _ = self.sift.detectAndCompute(small, None)
            self.times.append((time.perf_counter() - started) * 1e3)
            self.keypoints.append(len(found))
        finally:
            cv2.setNumThreads(previous)

    def summary(self) -> dict:
        return {
            "frames": len(self.times),
            "p50_ms": _p(self.times, 50),
            "p95_ms": _p(self.times, 95),
            "keypoints_p50": _p(self.keypoints, 50),
        }


def sift_reference(images: list[np.ndarray], resize_max: int, contrast_threshold: float | None = None) -> dict:
    """:class:`SiftReference` on every frame: p50/p95 ms."""
    reference = SiftReference(resize_max, contrast_threshold)
    for image in images:
        reference(image)
    return reference.summary()


def stage_table(records: list[dict]) -> dict:
    """Per profiler stage: p50/p95 ms over the frames where it ran, and the share of frames."""
    stages: dict[str, list[float]] = {}
    for record in records:
        for stage, ms in (record.get("timings_ms") or {}).items():
            if ms > 0.0:
                stages.setdefault(stage, []).append(float(ms))
    count = max(len(records), 1)
    table = {s: {"p50": _p(v, 50), "p95": _p(v, 95), "share": round(len(v) / count, 3)} for s, v in sorted(stages.items())}
    totals = [float((r.get("timings_ms") or {}).get("total", 0.0)) for r in records]
    table["total"] = {"p50": _p(totals, 50), "p95": _p(totals, 95), "share": 1.0}
    return table


def trial_table(results) -> dict:
    """The 2D-3D matching trials of a run (each place, or the pooled places, matched once)."""
    trials = [t for result in results for t in result.trials]
    if not trials:
        return {"trials": 0}
    match_ms = np.array([t.match_ms for t in trials])
    points = np.array([t.points for t in trials], dtype=np.float64)
    per_k = match_ms / np.maximum(points, 1.0) * 1e3
    return {
        "trials": len(trials),
        "match_ms": {"p50": _p(match_ms, 50), "p95": _p(match_ms, 95)},
        "points": {"p50": _p(points, 50), "p95": _p(points, 95)},
        "matches_p50": _p([t.matches for t in trials], 50),
        "ms_per_1000_points_p50": _p(per_k, 50),
        "pnp_ms": {"p50": _p([t.pnp_ms for t in trials], 50), "p95": _p([t.pnp_ms for t in trials], 95)},
    }


def _run_summary(records, results, thresholds, sift_p50) -> dict:
    from .tracking import mode_summary

    summary = mode_summary(records, thresholds)
    summary["timing_ms"] = stage_table(records)
    summary["matching_trials"] = trial_table(results)
    total = summary["timing_ms"]["total"]
    if sift_p50:
        summary["over_sift_p50"] = {"p50": round(total["p50"] / sift_p50, 3), "p95": round(total["p95"] / sift_p50, 3)}
    return summary


def _split(records, results, thresholds, sift_p50) -> dict:
    """The stream's tracked frames (the network skipped) and its relocalized ones, apart."""
    out = {}
    for kind, keep in (
        ("tracked", lambda r: r.get("prior_used") == "tracking"),
        ("relocalized", lambda r: r.get("prior_used") != "tracking"),
    ):
        chosen = [i for i, r in enumerate(records) if keep(r)]
        if chosen:
            rows = [records[i] for i in chosen]
            out[kind] = {
                "frames": len(chosen),
                "timing_ms": stage_table(rows),
                "matching_trials": trial_table([results[i] for i in chosen]),
            }
    return out


def latency_report(
    dataset, map_path=None, profile="default", queries_limit: int = 0, progress: bool = True, records_dir=None, tracking_rung=None
) -> dict:
    """The report (module doc)."""
    from ..config import load_profile
    from ..eval.evaluate import default_thresholds
    from ..images import read_image
    from ..localize.localizer import Localizer
    from ..localize.records import frame_record, with_truth
    from ..machine import machine_description
    from ..stream.tracking import Tracker, stream_stamp
    from ..threads import configure_threads
    from .baselines import dataset_map, dataset_queries

    root = Path(dataset)
    profile = load_profile(profile) if isinstance(profile, (str, os.PathLike)) else profile
    map_images, images_dir, queries, gt = dataset_queries(root)
    queries = sorted(queries, key=lambda q: q[0])
    if queries_limit:
        queries = queries[:queries_limit]
    if not queries:
        raise ValueError(f"{root}: no queries with ground truth to time")
    map, source, build_s = dataset_map(root, map_images, profile, map_path, progress=progress)
    thresholds = default_thresholds(map)
    images = [read_image(images_dir / name) for name, _ in queries]
    load_start = _load()
    sgemm = sgemm_gflops()
    resize_max = int(profile.features.resize_max)
    sift_before = sift_reference(images, resize_max)
    interval = float(profile.stream.frame_interval_s)
    records, results, sift, threads, checks = {}, {}, {}, {}, {}
    # tracking_rung (keypoints, resize_max): a second stream run with that tracking rung, beside the profile's
    modes = {"per_frame": profile, "stream": profile}
    if tracking_rung is not None:
        modes["stream_rung"] = profile.replace(stream={"max_keypoints": int(tracking_rung[0]), "resize_max": int(tracking_rung[1])})
    for mode, mode_profile in modes.items():
        streaming = mode != "per_frame"
        # each run with the thread policy its program sets once (hierloc.threads), never per frame
        threads[mode] = configure_threads(mode_profile, stream=streaming)
        localizer = Localizer(map, mode_profile)
        runner = Tracker(localizer) if streaming else localizer
        interleaved = SiftReference(resize_max)  # beside the run, frame by frame: the same load
        records[mode], results[mode] = [], []
        bar = Progress(len(queries), f"latency {mode}", enabled=progress, logger=log)
        for index, ((name, camera), image) in enumerate(zip(queries, images)):
            interleaved(image)
            started = time.time()
            if streaming:
                result = runner.localize(image, camera, stamp=stream_stamp(name, index, interval))
            else:
                result = runner.localize(image, camera)
            records[mode].append(with_truth(frame_record(localizer, index, name, started, result), gt[name]))
            results[mode].append(result)
            bar.update(1, name)
        check = getattr(runner, "check", None)  # a stream's background checks: what decided each (stream.check_first)
        if check is not None:
            checks[mode] = check.counts()
        runner.close()
        sift[mode] = interleaved.summary()
    # the pipeline's keypoint count (OpenCV's default contrast finds far fewer on indoor frames)
    profile_sift = sift_reference(images, resize_max, profile.features.contrast_threshold)
    sift_after = sift_reference(images, resize_max)
    if records_dir is not None:
        from ..atomic import write_text_atomic

        Path(records_dir).mkdir(parents=True, exist_ok=True)
        for run, rows in records.items():
            write_text_atomic(Path(records_dir) / f"{run}.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    runs = {mode: _run_summary(records[mode], results[mode], thresholds, sift[mode]["p50_ms"]) for mode in records}
    for mode in runs:
        runs[mode]["sift_interleaved"] = sift[mode]
        runs[mode]["threads"] = threads[mode]
    for mode in runs.keys() - {"per_frame"}:
        runs[mode]["frames_by_kind"] = _split(records[mode], results[mode], thresholds, sift[mode]["p50_ms"])
    for mode in runs.keys() - {"per_frame"}:
        stream = modes[mode].stream
        runs[mode]["tracking_rung"] = {"max_keypoints": int(stream.max_keypoints), "resize_max": int(stream.resize_max)}
        runs[mode]["background_checks"] = checks.get(mode)
    return {
        "benchmark": "latency",
        "dataset": root.name,
        "machine": machine_description(),
        "load_average": {"start": load_start, "end": _load()},
        "map": {"source": source, "build_s": build_s, "keyframes": map.num_keyframes, "points": map.num_points},
        "profile": profile.name,
        "thresholds_m": list(thresholds),
        "queries": len(queries),
        "sgemm_one_thread": sgemm,
        # each run's ratios divide by the plain SIFT interleaved with it (runs.*.sift_interleaved: the same load)
        "sift_reference": {
            "before": sift_before,
            "after": sift_after,
            "profile_contrast": {"contrast_threshold": profile.features.contrast_threshold, **profile_sift},
        },
        "runs": runs,
        "goals": {
            "stream_p50_over_sift": {"value": runs["stream"].get("over_sift_p50", {}).get("p50"), "goal": 1.3},
            "stream_p95_over_sift": {"value": runs["stream"].get("over_sift_p50", {}).get("p95"), "goal": 1.8},
            "per_frame_p50_over_sift": {"value": runs["per_frame"].get("over_sift_p50", {}).get("p50"), "goal": 1.8},
        },
    }


def add_parsers(verbs) -> None:
    p = verbs.add_parser("latency", help="per-frame and stream runs against a plain SIFT on the same frames: per-stage p50/p95, ratios")
    p.add_argument("dataset", help="dataset folder (../shared/data layout)")
    p.add_argument("--map", default=None, help="a hierloc map of the dataset with keyframe descriptors (default: built)")
    p.add_argument("--profile", default="default")
    p.add_argument("--queries", type=int, default=0, help="the first N queries in time order (0: all)")
    p.add_argument("--out", default=None, help="write the JSON report here too")
    p.add_argument(
        "--tracking-rung",
        default=None,
        metavar="KP:PX",
        help="also a stream run with this tracking rung (stream.max_keypoints:stream.resize_max, 0: the profile's), "
        "beside the profile's stream run",
    )
    p.add_argument("--records", default=None, metavar="DIR", help="write each run's records (per_frame, stream .jsonl) here")
    p.set_defaults(func=cmd_latency)


def cmd_latency(args) -> int:
    from ..atomic import write_json_atomic

    if args.queries < 0:
        raise ValueError("--queries must be >= 0")
    rung = None
    if args.tracking_rung is not None:
        try:
            rung = tuple(int(v) for v in args.tracking_rung.split(":"))
        except ValueError:
            rung = ()
        if len(rung) != 2 or min(rung) < 0:
            raise ValueError(f"--tracking-rung must be KP:PX (two integers >= 0), got {args.tracking_rung!r}")
    report = latency_report(args.dataset, args.map, args.profile, args.queries, records_dir=args.records, tracking_rung=rung)
    if args.out:
        write_json_atomic(Path(args.out), report)
    print(json.dumps(report, indent=1))
    return 0


def latency_markdown(reports: dict) -> list[str]:
    """The ``hierloc-bench results`` page's section for :func:`latency_report` reports (name -> report):
    per dataset the plain SIFT, each run's total against it, and every stage's p50 (issue 31)."""
    if not reports:
        return []
    lines = [
        "## A frame's cost against its own features",
        "",
        "`hierloc-bench latency DATASET --map MAP` on each map above, after its evaluation (issue 31). Each ratio divides",
        f"by a plain OpenCV SIFT ({SIFT_FEATURES:,} features, {SIFT_THREADS} threads, OpenCV's contrast) timed between the run's",
        "frames, on the same frames at the same size; *per frame*: the hierarchy on every frame (`hierloc replay`);",
        "*stream*: the queries tracked as one camera's stream (`replay --stream`), whose `total` includes the tracker's",
        "own work. Times are of this run only: compare ratios, not milliseconds across runs.",
        "",
        "| dataset | plain SIFT p50 (per frame / stream run) | per frame p50 / p95 | over SIFT | stream p50 / p95 | over SIFT "
        "| network frames (stream) | sgemm, 1 thread |",
        "|---|---|---|---|---|---|---|---|",
    ]
    stages = ("features", "network", "global_search", "clustering", "matching", "pnp", "total")
    detail = [f"| dataset | run | {' | '.join(stages)} |", "|---|---|" + "---|" * len(stages)]

    def total_ms(run) -> str:
        return f"{run['timing_ms']['total']['p50']:.1f} / {run['timing_ms']['total']['p95']:.1f} ms"

    for name, report in reports.items():
        frame, stream = report["runs"]["per_frame"], report["runs"]["stream"]
        over = stream["over_sift_p50"]
        lines.append(
            f"| {name} | {frame['sift_interleaved']['p50_ms']:.1f} / {stream['sift_interleaved']['p50_ms']:.1f} ms | {total_ms(frame)} | "
            f"{frame['over_sift_p50']['p50']:.2f}x | {total_ms(stream)} | {over['p50']:.2f} / {over['p95']:.2f}x | "
            f"{100 * stream.get('network_share', 0.0):.1f} % | {report['sgemm_one_thread']['gflops']:.0f} GFLOP/s |"
        )
        for label, run in (("per frame", frame), ("stream", stream)):
            cells = [f"{run['timing_ms'][s]['p50']:.2f}" if s in run["timing_ms"] else "-" for s in stages]
            detail.append(f"| {name} | {label} | {' | '.join(cells)} |")
    caption = "Every stage's p50 (ms), over the frames that ran it (a stream's network and global search: its relocalizations):"
    return [*lines, "", caption, "", *detail, ""]
