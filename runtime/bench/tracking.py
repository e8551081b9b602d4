"""``hierloc-bench tracking DATASET``: a sequence localized frame by frame and as a tracked stream,
interleaved, then a spliced copy of it with jumps (issue 19's table).

* **in order**: the dataset's queries in name order (time order for TUM stamps and KITTI frame
  numbers), each frame localized by the per-frame localizer (``mnv_sift``) and by the
  :class:`~hierloc.stream.tracking.Tracker` (``mnv_sift_stream``) one after the other, so both see the
  same machine load; per mode: p50/p95 per stage and total, recall at the thresholds, the share
  of frames where the network ran, tracked frames, guided frames, wrong-but-consistent poses
  (consistent and more than 0.5 m off), unconfirmed poses published;
* **spliced** (``--segment L --jump J``): segments of L queries, each next segment J queries
  further on than where the last one ended (a kidnapped camera), played as one stream whose
  stamps go on as the original sequence's (so the jump is not excused by a time gap); per jump:
  frames until the first correct pose (within the largest threshold) and until the first
  consistent pose, and every wrong pose marked consistent.

The map: ``--map`` (e.g. the one ``hierloc-bench results`` cached) or built from the known poses.
JSON on stdout (``--out`` writes it too), with the machine and its load averages.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ..log import Progress, get_logger

log = get_logger("bench.tracking")

STAGES = ("network", "features", "clustering", "matching", "pnp", "total")


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def mode_summary(records: list[dict], thresholds) -> dict:
    from ..eval.report import summarize
    from ..stream.summary import stream_summary

    summary = summarize(records, thresholds)
    stream = stream_summary(records)
    keep = ("queries", "localized", "recall", "median_position_error_m", "inlier_matches")
    out = {k: summary[k] for k in keep}
    out["timing_ms"] = {s: summary["timing_ms"].get(s, {"p50": 0.0, "p95": 0.0}) for s in STAGES}
    out.update(
        network_share=stream["network_share"],
        tracking_share=stream["tracking_share"],
        guided_share=round(sum(1 for r in records if r.get("path") == "guided") / len(records), 4) if records else None,
        wrong_consistent_poses=stream["wrong_consistent_poses"],
        unconfirmed_poses=stream["unconfirmed_poses"],
        wrong_poses=sum(1 for r in records if r["success"] and (r.get("position_error_m") or 0.0) > 0.5),
    )
    return out


def spliced_order(count: int, segment: int, jump: int) -> list[tuple[int, int]]:
    """``[(query index, position in the original sequence)]``: segments of ``segment`` queries,
    each starting ``jump`` queries after the previous one's end (wrapping around), played at the
    original sequence's positions 0, 1, 2, ... (its stamps). ``segment`` 0: no spliced run (``[]``);
    ``jump`` 0: the segments back to back (a fresh stream of the sequence, cut where the jumps would be)."""
    order, start = [], 0
    while segment and len(order) < count:
        order.extend((start + i) % count for i in range(segment))
        start = (start + segment + jump) % count
    return [(q, position) for position, q in enumerate(order[:count])]


def tracking_report(
    dataset, map_path=None, profile="default", queries_limit: int = 0, segment: int = 20, jump: int = 30, progress=True, records_dir=None
):
    """The report (module doc); ``records_dir``: each run's schema-1 records as ``<run>.jsonl`` there."""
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
    profile = profile.replace(localizer={"prior": "retrieval"})
    configure_threads(profile)
    map_images, images_dir, queries, gt = dataset_queries(root)
    queries = sorted(queries, key=lambda q: q[0])
    if queries_limit:
        queries = queries[:queries_limit]
    map, source, build_s = dataset_map(root, map_images, profile, map_path, progress=progress)
    thresholds = default_thresholds(map)
    interval = float(profile.stream.frame_interval_s)
    stamps = [stream_stamp(n, i, interval) for i, (n, _) in enumerate(queries)]
    per_frame = Localizer(map, profile)
    tracker = Tracker(Localizer(map, profile))
    load_start = _load()
    records = {"per_frame": [], "stream": []}
    bar = Progress(len(queries), "tracking in order", enabled=progress, logger=log)
    for index, (name, camera) in enumerate(queries):
        image = read_image(images_dir / name)
        for mode in ("per_frame", "stream"):
            started = time.time()
            if mode == "stream":
                result = tracker.localize(image, camera, stamp=stamps[index])
            else:
                result = per_frame.localize(image, camera)
            records[mode].append(with_truth(frame_record(per_frame, index, name, started, result), gt[name]))
        bar.update(1, name)
    load_in_order = _load()

    # the spliced stream: a fresh tracker, the original sequence's stamps
    spliced_tracker = Tracker(Localizer(map, profile))
    order = spliced_order(len(queries), segment, jump)
    spliced = []
    bar = Progress(len(order), "tracking spliced", enabled=progress, logger=log)
    for query, position in order:
        name, camera = queries[query]
        result = spliced_tracker.localize(read_image(images_dir / name), camera, stamp=stamps[position])
        spliced.append(with_truth(frame_record(per_frame, position, name, time.time(), result), gt[name]))
        bar.update(1, name)
    correct_m = max(thresholds)
    jumps = []
    for start in range(segment, len(spliced), segment or len(spliced) + 1):
        after = spliced[start : start + segment]
        correct = next((i for i, r in enumerate(after) if r["success"] and r["position_error_m"] <= correct_m), None)
        confirmed = next((i for i, r in enumerate(after) if r["consistent"] is True), None)
        jumps.append(
            {
                "at": start,
                "frames_to_correct": None if correct is None else correct + 1,
                "frames_to_consistent": None if confirmed is None else confirmed + 1,
            }
        )
    to_correct = [j["frames_to_correct"] for j in jumps if j["frames_to_correct"] is not None]
    if records_dir is not None:
        from ..atomic import write_text_atomic

        Path(records_dir).mkdir(parents=True, exist_ok=True)
        for run, rows in (*records.items(), ("spliced", spliced)):
            write_text_atomic(Path(records_dir) / f"{run}.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    return {
        "benchmark": "tracking",
        "dataset": root.name,
        "machine": machine_description(),
        "load_average": {"start": load_start, "after_in_order": load_in_order, "end": _load()},
        "map": {"source": source, "build_s": build_s, "keyframes": map.num_keyframes, "points": map.num_points},
        "profile": profile.name,
        "thresholds_m": list(thresholds),
        "queries": len(queries),
        "in_order": {mode: mode_summary(rows, thresholds) for mode, rows in records.items()},
        "total_p50_ratio": _ratio(records),
        "spliced": {
            "segment": segment,
            "jump": jump,
            "frames": len(spliced),
            "jumps": jumps,
            "frames_to_correct_max": max(to_correct) if to_correct else None,
            "jumps_never_correct": sum(1 for j in jumps if j["frames_to_correct"] is None),
            "summary": mode_summary(spliced, thresholds) if spliced else None,
            "wrong_consistent": [r["name"] for r in spliced if r["consistent"] and (r.get("position_error_m") or 0.0) > 0.5],
        },
    }


def _ratio(records) -> float | None:
    totals = {m: np.median([r["timings_ms"]["total"] for r in rows]) for m, rows in records.items() if rows}
    if len(totals) < 2 or not totals["per_frame"]:
        return None
    return round(float(totals["stream"] / totals["per_frame"]), 3)


def add_parsers(verbs) -> None:
    p = verbs.add_parser("tracking", help="a sequence frame by frame vs tracked as a stream, interleaved, and spliced with jumps")
    p.add_argument("dataset", help="dataset folder (../shared/data layout)")
    p.add_argument("--map", default=None, help="a hierloc map of the dataset with keyframe descriptors (default: built)")
    p.add_argument("--profile", default="default")
    p.add_argument("--queries", type=int, default=0, help="the first N queries in order (0: all)")
    p.add_argument("--segment", type=int, default=20, help="spliced: queries per segment (0: no spliced run)")
    p.add_argument("--jump", type=int, default=30, help="spliced: queries skipped between segments (0: none; refused with --segment 0)")
    p.add_argument("--out", default=None, help="write the JSON report here too")
    p.add_argument("--records", default=None, metavar="DIR", help="write each run's records (per_frame, stream, spliced .jsonl) here")
    p.set_defaults(func=cmd_tracking)


def cmd_tracking(args) -> int:
    from ..atomic import write_json_atomic
    from .options import refuse_ignored

    if args.segment < 0 or args.jump < 0 or args.queries < 0:
        raise ValueError("--segment, --jump and --queries must be >= 0")
    refuse_ignored(args, "tracking")
    report = tracking_report(args.dataset, args.map, args.profile, args.queries, args.segment, args.jump, records_dir=args.records)
    if args.out:
        write_json_atomic(Path(args.out), report)
    print(json.dumps(report, indent=1))
    return 0
