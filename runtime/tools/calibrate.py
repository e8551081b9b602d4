"""``hierloc calibrate``: the per-stage cost model and per-setting recall of this device, written
as a device cost model file (``--out devices/NAME.yaml``) that the governor reads (``--device``).

An operator's tool, run once per board (not a benchmark, not on the per-frame path): every query
under every setting of a grid, interleaved (each frame runs all settings, in a rotating order);
per-stage costs fitted as functions of the knobs (SIFT vs working pixels and keypoints, matching
vs keypoints x place points per ε, PnP vs matches x RANSAC iterations) and the recall of each
setting; the file is checked by loading it back. ``hierloc-bench calibrate`` is the same verb.
The data arguments and report helpers here are shared with ``hierloc-bench concurrency|budget``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..config import GovernorSetting
from ..localize.places import Trial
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

#: The stream's tracking rungs measured (stream.max_keypoints, stream.resize_max, stream.search_radius_px; 0: the
#: profile's): the profile's own, then smaller working sizes (SIFT's cost follows its pixels, hardly its keypoints),
#: down to 240 px: a budget of half the free stream's p50 needs the tracked frame's features at about a third of
#: the 480 px rung's (tum_rpy, loaded: the 400 px rung alone was over it). The 320 and 240 px rungs also with
#: the window scaled to their size (the profile's 24 px is set at 480 px; a prediction off by so many 480 px
#: pixels is off by half as many at 240): kitti07's 240 x 72 frames, guided matching 3.0 -> 1.9 ms a tracked
#: frame at 12 px, as many frames tracked (48-50 of 80).
#: (max_keypoints, resize_max, guided window (0: the profile's)[, kind]); a flow rung's size and window
#: are its refreshing SIFT pass's (hierloc.stream.flow)
DEFAULT_TRACKING_RUNGS = (
    (0, 0, 0.0),
    (0, 480, 0.0),
    (0, 400, 0.0),
    (0, 480, 16.0),
    (0, 320, 0.0),
    (0, 240, 0.0),
    (0, 320, 16.0),
    (0, 240, 12.0),
)
#: the optical-flow rung (``--flow-rung``), measured only when asked: calibrated on a free stream, whose
#: relocalizations leave hundreds of inliers to follow, it predicted 5 ms for kitti07's tracked frames; under
#: half the free stream's p50 the frames it followed had 60-120 (the flow needs stream.min_inliers), most
#: fell back to a SIFT pass after the flow, and 53 % of frames were over the budget (5 % without the rung)
FLOW_RUNG = (0, 240, 0.0, "flow")

#: column of each Trial field in the calibration log
TRIAL = {name: i for i, name in enumerate(Trial._fields)}


def add_arguments(p) -> None:
    data_arguments(p, gt=False)
    p.add_argument("--out", required=True, help="device cost model YAML to write (e.g. devices/BOARD.yaml; use it with --device)")
    p.add_argument("--name", default=None, help="device name (default: the file's stem)")
    p.add_argument("--frames", type=int, default=60, help="queries used, evenly spaced (0: all)")
    p.add_argument(
        "--stream-frames",
        type=int,
        default=40,
        help="the first N queries in time order streamed once per tracking rung (0: no tracking rungs measured)",
    )
    p.add_argument(
        "--flow-rung",
        action="store_true",
        help="also measure the optical-flow tracking rung (hierloc.stream.flow; off: it did not hold a budget, docs/LATENCY.md)",
    )
    p.add_argument("--report", default=None, help="also write the calibration report (JSON) here")
    p.set_defaults(func=cmd_calibrate)


def data_arguments(p, gt: bool) -> None:
    p.add_argument("--map", required=True)
    p.add_argument("--images", required=True)
    p.add_argument("--queries", required=True, help="queries_with_intrinsics.txt")
    p.add_argument("--gt", required=gt, default=None, help="queries_gt.txt")
    p.add_argument("--threshold", type=float, default=0.25, help="recall threshold (map units; 0.002 for templering)")
    p.add_argument("--profile", default="default")


def load_inputs(args):
    from ..config import load_profile
    from ..formats.inputs import inside_folder
    from ..formats.queries import load_dataset_queries, load_queries_gt
    from ..images import read_image
    from ..map import Map

    check_data_outputs(args)
    profile = load_profile(args.profile)
    configure_threads(profile)
    built = Map.load(args.map)
    queries = load_dataset_queries(args.queries)
    gt = load_queries_gt(args.gt) if getattr(args, "gt", None) else None
    images = {name: read_image(inside_folder(Path(args.images), name, "--images")) for name, _ in queries}
    return profile, built, queries, gt, images


#: the most queries a calibration (or a bench verb on its data) takes: each is localized once per setting
MAX_CALIBRATION_FRAMES = 100_000


def check_data_outputs(args) -> None:
    """``--out`` and ``--report`` of calibrate (and the bench verbs on its data) against every input
    and each other, and ``--frames`` in range, before anything is read or written (issue 28)."""
    from ..formats.inputs import argument_paths, check_number, check_outputs

    frames = getattr(args, "frames", None)
    if frames is not None:
        check_number(frames, "--frames", 0, MAX_CALIBRATION_FRAMES)
    stream_frames = getattr(args, "stream_frames", None)
    if stream_frames is not None:
        check_number(stream_frames, "--stream-frames", 0, MAX_CALIBRATION_FRAMES)
    outputs = [
        (name, Path(value)) for name, value in (("--out", getattr(args, "out", None)), ("--report", getattr(args, "report", None))) if value
    ]
    read = argument_paths(args, ("--map", "--images", "--queries", "--gt", "--profile", "--device"))
    check_outputs(outputs, read, open_folders=("--images",))


def report_header() -> dict:
    from ..machine import machine_description

    return {"machine": machine_description(), "load_average": [round(x, 2) for x in os.getloadavg()]}


def emit_report(report: dict, out: str | None) -> int:
    report["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(report, indent=1))
    if out:
        from ..atomic import write_json_atomic

        write_json_atomic(Path(out), report)
    return 0


def percentile(values, q=50) -> float | None:
    values = np.asarray(values, dtype=np.float64)
    return round(float(np.percentile(values, q)), 3) if len(values) else None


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


def _refuse_ignored(args) -> None:
    """``--threshold`` without ``--gt`` (every pose found counts: no error to hold to it) and ``--flow-rung``
    with ``--stream-frames 0`` (no tracking rung is measured) would change nothing: refused, before any work."""
    from ..options import given_options

    given = given_options(args)
    if "threshold" in given and not args.gt:
        raise ValueError("calibrate: --threshold: only with --gt (without ground truth every pose found counts); refused")
    if "flow_rung" in given and not args.stream_frames:
        raise ValueError("calibrate: --flow-rung: only with --stream-frames > 0 (no tracking rung is measured); refused")


def cmd_calibrate(args) -> int:
    from ..config import DeviceConfig, MatchingCost
    from ..geometry import pose_error
    from ..localize.localizer import Localizer
    from ..profiler import STAGES

    _refuse_ignored(args)
    profile, built, queries, gt, images = load_inputs(args)
    # what a governor runs: no governor of its own, the network on every frame (a governed localizer has no cascade)
    profile = profile.replace(governor={"enabled": False}, retrieval={"cascade": "none"})
    out = Path(args.out)
    name = args.name or out.stem
    in_order = sorted(queries, key=lambda q: q[0])[: args.stream_frames]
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
    places = []  # hierloc.localize.places.Trial of every frame: (epsilon, keypoints, points, matches, iterations, match_ms, pnp_ms)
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
            f"hierloc calibrate on {args.map} ({len(queries)} queries x {len(grid)} settings), "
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
        s = grid[i] = dataclasses.replace(  # a setting is a frozen record: the measured one replaces it
            s,
            recall=round(float(recall), 4),
            keypoints=round(float(np.median([r[1] for r in rows])), 1),
            working_mpixels=round(float(np.median([r[2] for r in rows])), 4),
            places_tried=round(float(np.mean([r[3] for r in rows])), 3),
            total_ms=round(float(np.median([r[0]["total"] for r in rows])), 3),
        )
        per_setting.append(
            {
                "knobs": s.to_knobs().as_dict(),
                "recall": s.recall,
                "localized": sum(r[4] is not None for r in rows),
                "median_error": percentile(errors),
                "stages_ms_p50": {st: percentile([r[0][st] for r in rows]) for st in STAGES},
            }
        )
    _place_quantities(grid, frames, log)
    device.settings = grid
    rungs = DEFAULT_TRACKING_RUNGS + ((FLOW_RUNG,) if getattr(args, "flow_rung", False) else ())
    device.tracking_rungs = tracking_rungs(built, profile, in_order, images, gt, threshold, rungs) if in_order else []
    report = {
        **report_header(),
        "map": args.map,
        "queries": len(queries),
        "threshold": threshold,
        "device": to_dict_device(device),
        "settings": per_setting,
    }
    for entry, s in zip(per_setting, grid):
        from ..localize.costs import CostModel

        entry["model_total_ms"] = round(float(CostModel(device, True, device.concurrent).stages_ms(s).sum()), 3)
        entry["measured_total_ms_p50"] = s.total_ms
    command = (
        f"hierloc calibrate --map {args.map} --images {args.images} --queries {args.queries}"
        f"{' --gt ' + args.gt if args.gt else ''} --threshold {threshold} --frames {args.frames} "
        f"--stream-frames {args.stream_frames} --out {args.out}"
    )
    write_device_file(out, device, command)
    return emit_report(report, args.report)


def tracking_rungs(built, profile, queries, images, gt, threshold: float, rungs=DEFAULT_TRACKING_RUNGS) -> list:
    """Each tracking rung measured on a stream of ``queries`` (in time order): the tracked frames'
    per-stage p50 (ms), every frame's total p50, the stream's recall at ``threshold`` (a pose
    counts when it is within it of ``gt``, or, without ``gt``, when the tracker found one) and
    the tracked share. One tracker per rung, interleaved frame by frame in a rotating order (as the
    settings are: a shared machine's load swings then move every rung alike), with the thread policy
    of a process that tracks a stream (``stream.tracking_threads``, what ``replay --stream`` and
    ``serve`` set). One untimed stream of the first queries first (first-call costs). A flow rung's
    stages are those of all its tracked frames too: its flow frames (the flow as features, no
    matching), the SIFT passes that refresh its tracks and those after a failed flow (the flow and the
    SIFT pass): what a tracked frame at that rung costs on this stream (the flow frames' own p50 is
    printed beside)."""
    from ..config import TrackingRung
    from ..geometry import pose_error
    from ..localize.localizer import Localizer
    from ..stream.tracking import Tracker, stream_stamp

    interval = float(profile.stream.frame_interval_s)
    configure_threads(profile, stream=True)  # once, for the streams below (never per frame)
    trackers, rung_profiles = [], []
    rungs = [(*rung, "features")[:4] for rung in rungs]
    own_size = int(profile.stream.resize_max or profile.features.resize_max)
    for max_keypoints, resize_max, radius, kind in rungs:
        stream = {"max_keypoints": int(max_keypoints), "resize_max": int(resize_max), "tracking": kind}
        if radius:
            stream["search_radius_px"] = float(radius)
        if 0 < int(resize_max) < own_size and profile.stream.budget_min_inliers:
            # a rung under the stream's own size runs only where that one does not fit the budget, and there a guided
            # pose of stream.budget_min_inliers stands (Tracker._guided_stands, _inlier_bar): measured so. At the
            # stream's bar kitti07's 240 x 72 frames never tracked (50-99 inliers), and the rung's stages read 0 ms
            stream["min_inliers"] = min(int(profile.stream.budget_min_inliers), int(profile.stream.min_inliers))
        rung_profile = profile.replace(stream=stream)
        tracker = Tracker(Localizer(built, rung_profile))
        for index, (name, camera) in enumerate(queries[:3]):  # untimed: buffers, FLANN, numba
            tracker.localize(images[name], camera, stamp=stream_stamp(name, index, interval))
        tracker.reset()
        trackers.append(tracker)
        rung_profiles.append(rung_profile)
    streams = [[] for _ in rungs]
    for index, (name, camera) in enumerate(queries):
        for k in range(len(trackers)):
            i = (index + k) % len(trackers)
            streams[i].append((name, trackers[i].localize(images[name], camera, stamp=stream_stamp(name, index, interval))))
    for tracker in trackers:
        tracker.close()
    measured = []
    for (max_keypoints, resize_max, radius, kind), rung_profile, results in zip(rungs, rung_profiles, streams):
        tracked = [r.timings for _, r in results if r.prior_used == "tracking"]
        flowed = [r.timings for _, r in results if r.path == "flow"]
        hits = 0
        for name, r in results:
            if r.success and gt is not None and name in gt:
                hits += pose_error(r.world_from_camera, gt[name])[0] <= threshold
            elif r.success and gt is None:
                hits += 1

        def p50(stage, rows=tracked):
            return round(float(np.median([t[stage] for t in rows])), 3) if rows else 0.0

        measured.append(
            TrackingRung(
                max_keypoints=int(max_keypoints),
                resize_max=int(resize_max),
                search_radius_px=float(rung_profile.stream.search_radius_px),
                features_ms=p50("features"),
                matching_ms=p50("matching"),
                pnp_ms=p50("pnp"),
                total_ms=p50("total", [r.timings for _, r in results]),
                recall=round(hits / len(results), 4),
                tracked_share=round(len(tracked) / len(results), 4),
                kind=kind,
            )
        )
        flow = f" ({len(flowed)} of {len(tracked)} tracked frames by flow, {p50('total', flowed)} ms p50)" if kind == "flow" else ""
        print(f"calibrate: tracking rung {max_keypoints}:{resize_max}:{radius or 'profile'}{flow} measured", file=sys.stderr)
    return measured


def write_device_file(out: Path, device, command: str = "") -> None:
    """Write ``device`` as a device cost model file (its fields at the top level), atomically,
    and check that it loads back through :func:`hierloc.config.load_device` to the same table."""
    import yaml

    from ..atomic import write_text_atomic
    from ..config import load_device

    out = Path(out)
    text = (
        f"# Device cost model written by hierloc calibrate ({device.source}).\n"
        + (f"# Regenerate: {command}\n" if command else "")
        + "# Use it with --budget MS --device THIS_FILE (or governor.device: THIS_FILE in a profile).\n"
        + yaml.safe_dump(to_dict_device(device), sort_keys=False)
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, text)
    if to_dict_device(load_device(out)) != to_dict_device(device):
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
        posed = rows[rows[:, TRIAL["iterations"]] > 0] if len(rows) else rows
        grid[i] = dataclasses.replace(
            s,
            place_points=round(float(np.median(rows[:, TRIAL["points"]])), 1) if len(rows) else 0.0,
            matches=round(float(np.median(rows[:, TRIAL["matches"]])), 1) if len(rows) else 0.0,
            pose_iterations_run=round(float(np.median(posed[:, TRIAL["iterations"]])), 1) if len(posed) else 0.0,
        )


def to_dict_device(device) -> dict:
    import dataclasses

    return dataclasses.asdict(device)
