"""``hierloc-bench grow DATASET``: a map grown by a second session (issue 29), against the map built
from every frame with known poses.

The dataset's map images (known poses) are split into two sessions (``--split alternate``: even and
odd images in name order, the same ground seen twice; ``halves``: the first and the second half in
time). Session 1 is built with its poses; session 2's images, poses withheld, go through
``hierloc map update`` (:func:`hierloc.build.update.update_map`); the union is built with every pose (the
rebuild an update saves). Reported: the share of session 2 added, the added keyframes' position and
rotation errors against their known poses, the dataset's queries replayed on the grown and on the
full map (recall, and the full map's median error: the localizer's own on this dataset), the times
of the update and of the rebuild, and the goals of the issue as booleans; ``floor_over_rebuild``: the
update's share that comes before any extension (the session's features and its localization: on two halves
of a small scene about 0.44x of a rebuild here, so the 0.5x goal leaves the extension ~0.06x). ``--repeats N``: the update
and the rebuild timed N times in turns, the ratio their median (one pair swung 0.55-0.61x on a
shared 2-core host, docs/DECISIONS.md).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..log import get_logger

logger = get_logger("bench")

THRESHOLDS_M = (0.01, 0.05, 0.1, 0.25, 0.5)


def split_sessions(map_images: list, split: str) -> tuple[list, list]:
    ordered = sorted(map_images, key=lambda kf: kf.name)
    if split == "alternate":
        return ordered[0::2], ordered[1::2]
    if split == "halves":
        half = len(ordered) // 2
        return ordered[:half], ordered[half:]
    raise ValueError(f"unknown split {split!r}: alternate or halves")


def _replay(map, images_dir, queries, gt, profile, folder: Path, label: str) -> dict:
    from ..stream.replay import replay

    report = replay(map, images_dir, folder / f"{label}.jsonl", queries=queries, gt=gt, profile=profile, progress=False)
    return {
        "localized": report["localized"],
        "queries": report["queries"],
        "recall": report.get("recall"),
        "median_position_error_m": report.get("median_position_error_m"),
        "median_rotation_error_deg": report.get("median_rotation_error_deg"),
        "common_offset": report.get("common_offset"),  # a grown map's frame against the ground truth's (a diagnostic)
        "total_ms_p50": (report.get("timing_ms") or {}).get("total", {}).get("p50"),
    }


def grow_report(
    dataset,
    split: str = "alternate",
    profile_name: str = "default",
    workers: int | None = None,
    min_inliers: int = 50,
    frame_interval: float | None = None,
    with_map_images: bool = True,
    keyframe_rule: bool = False,
    adjust: str = "off",
    repeats: int = 1,
) -> dict:
    """``adjust``: map update's ``--adjust`` (off, rounds, end), or several, comma-separated: as many
    updates of the same session 1, the first's entries at the top, every one's under ``variants``
    (its queries as ``grown`` for the first, ``grown_<mode>`` for the others). ``repeats``: the first
    mode's update and the rebuild timed this many times in turns (``update_over_rebuild_runs``), the
    ratio the goal judges their median."""
    from ..build.builder import build_map
    from ..config import load_profile
    from ..formats.dataset import dataset_queries
    from ..machine import machine_description

    map_images, images_dir, queries, gt = dataset_queries(dataset)
    first, second = split_sessions(map_images, split)
    cameras = {kf.camera for kf in second}
    if len(cameras) != 1:
        raise ValueError(f"{dataset}: session 2 has {len(cameras)} cameras; map update takes one camera per session")
    profile = load_profile(profile_name)
    if frame_interval is not None:
        profile = profile.replace(stream={"frame_interval_s": frame_interval})
    if not keyframe_rule:  # the full map keeps every frame: so does the update, to compare like with like
        profile = profile.replace(build={"keyframe_min_translation": 0.0, "keyframe_min_rotation_deg": 0.0})
    options = {"workers": workers, "progress": False}
    report: dict = {
        "dataset": str(dataset),
        "split": split,
        "map_images": with_map_images,
        "keyframe_rule": keyframe_rule,
        "frame_interval_s": profile.stream.frame_interval_s,
        "session_1": len(first),
        "session_2": len(second),
        "profile": profile_name,
        "adjust_modes": adjust,
    }
    modes = adjust.split(",")
    if not modes or any(m not in ("off", "rounds", "end") for m in modes) or len(set(modes)) != len(modes):
        raise ValueError(f"--adjust: off, rounds or end, or several of them comma-separated, got {adjust!r}")
    if repeats < 1:
        raise ValueError(f"--repeats must be at least 1, got {repeats}")
    report["load_1min_before"] = os.getloadavg()[0]
    t0 = time.perf_counter()
    base, _ = build_map(first, profile, **options)
    report["session_1_build_s"] = round(time.perf_counter() - t0, 2)
    camera = cameras.pop()
    update_images = images_dir if with_map_images else None
    grown_maps, variants = {}, {}
    for mode in modes:
        grown, variants[mode] = _update_and_measure(base, second, camera, profile, min_inliers, update_images, workers, mode)
        grown_maps["grown" if mode == modes[0] else f"grown_{mode}"] = grown
    report.update(variants[modes[0]])
    t0 = time.perf_counter()
    full, _ = build_map(map_images, profile, **options)
    report["rebuild_s"] = round(time.perf_counter() - t0, 2)
    ratios = [variants[modes[0]]["update_s"] / report["rebuild_s"]]
    for _ in range(repeats - 1):  # the update and the rebuild again, in turns: the host's drift lands on both
        update_s = _timed_update(base, second, camera, profile, min_inliers, update_images, workers, modes[0])
        t0 = time.perf_counter()
        build_map(map_images, profile, **options)
        ratios.append(update_s / (time.perf_counter() - t0))
    report["update_over_rebuild_runs"] = [round(r, 3) for r in ratios]
    maps = {"session_1": base, **grown_maps, "full": full}
    report["maps"] = {
        name: {"keyframes": m.num_keyframes, "points": m.num_points, "observations": m.num_observations} for name, m in maps.items()
    }
    with tempfile.TemporaryDirectory(prefix="hierloc-grow-") as folder:
        replays = {label: _replay(m, images_dir, queries, gt, profile, Path(folder), label) for label, m in maps.items()}
    report["queries"] = replays
    own = replays["full"]["median_position_error_m"]
    recall_full = replays["full"]["recall"] or {}
    for mode, label in zip(modes, grown_maps):
        recall = replays[label]["recall"] or {}
        variants[mode]["recall_difference_points"] = {
            key: round(100 * (recall.get(key, 0) - recall_full.get(key, 0)), 2) for key in sorted(recall_full)
        }
        variants[mode]["goals"] = _goals(variants[mode], own, report["rebuild_s"], ratios if mode == modes[0] else None)
    report.update(variants[modes[0]])
    if len(modes) > 1:
        report["variants"] = variants
    report["load_1min_after"] = os.getloadavg()[0]
    report["machine"] = machine_description()
    return report


def _goals(entries: dict, own, rebuild_s: float, ratios=None) -> dict:
    """The issue's goals for one update's entries (``own``: the full map's median query error; ``ratios``:
    update / rebuild of every timed pair, their median the cost)."""
    ratio = float(np.median(ratios)) if ratios else entries["update_s"] / rebuild_s
    entries["update_over_rebuild"] = round(ratio, 3)
    # what any update that localizes every frame pays before it extends the map: the session's own
    # features (the rebuild extracts the same images) and the localization, over the rebuild
    session_s, localize_s = (entries.get("update_stats") or {}).get("session_features_s"), entries.get("update_localize_s")
    if session_s is not None and localize_s is not None:
        entries["floor_over_rebuild"] = round((session_s + localize_s) / rebuild_s, 3)
    median = entries["added_median_position_error_m"]
    return {
        "added_at_least_95_percent": entries["added_share"] >= 0.95,
        "median_error_within_2x_localizer": bool(own and median is not None) and median <= 2 * own,
        "recall_within_3_points": all(abs(v) <= 3 for v in entries["recall_difference_points"].values()),
        "update_at_most_half_a_rebuild": entries["update_over_rebuild"] <= 0.5,
    }


def _run_update(base, second, camera, profile, min_inliers, map_images, workers, adjust: str) -> tuple:
    """(grown map, outcomes, stats, seconds): session 2 through :func:`hierloc.build.update.update_map`."""
    from ..build.update import update_map

    t0 = time.perf_counter()
    frames = [(kf.name, kf.path) for kf in second]
    grown, outcomes, stats = update_map(
        base, frames, camera, profile, "session 2", min_inliers, map_images=map_images, workers=workers, progress=False, adjust=adjust
    )
    return grown, outcomes, stats, time.perf_counter() - t0


def _timed_update(*args) -> float:
    """Seconds of one more update (:func:`_run_update`'s arguments; the map it gives is not kept)."""
    return _run_update(*args)[3]


def _update_and_measure(base, second, camera, profile, min_inliers, map_images, workers, adjust: str) -> tuple:
    """(grown map, its report entries): session 2 through :func:`hierloc.build.update.update_map`
    (with ``adjust``: its bundle adjustment), the added keyframes' errors against their known poses."""
    from ..geometry import pose_error

    report: dict = {"adjust": adjust}
    grown, outcomes, stats, seconds = _run_update(base, second, camera, profile, min_inliers, map_images, workers, adjust)
    report["update_s"] = round(seconds, 2)
    report["update_localize_s"], report["update_extend_s"] = stats["localize_s"], stats.get("extend_s")
    report["update_adjust_s"] = stats.get("adjust_s")
    report["update_stats"] = {k: v for k, v in stats.items() if isinstance(v, (int, float)) and not k.startswith("task")}
    truth = {kf.name: kf.world_from_camera for kf in second}
    errors = [
        pose_error(grown.keyframe_world_from_camera[k], truth[grown.keyframe_names[k]])
        for k in range(base.num_keyframes, grown.num_keyframes)
    ]
    position = [e[0] for e in errors]
    session = grown.metadata["sessions"][-1]
    report["session"] = {k: session[k] for k in ("frames", "localized", "confident", "added", "refused", "not_localized")}
    report["added_share"] = round(len(errors) / len(second), 3)
    report["added_median_position_error_m"] = float(np.median(position)) if position else None
    report["added_p90_position_error_m"] = float(np.percentile(position, 90)) if position else None
    report["added_median_rotation_error_deg"] = float(np.median([e[1] for e in errors])) if errors else None
    # per round of the update: a map grown toward new ground drifts with the rounds (no loop closure)
    added_round = dict(zip(session["frame"]["name"], session["frame"].get("round", [])))
    by_round: dict[int, list] = {}
    for k, e in zip(range(base.num_keyframes, grown.num_keyframes), position):
        by_round.setdefault(int(added_round.get(grown.keyframe_names[k], 0)), []).append(e)
    report["added_by_round"] = [
        {"round": r, "added": len(v), "median_position_error_m": round(float(np.median(v)), 4)} for r, v in sorted(by_round.items())
    ]
    report["update_rounds"] = session.get("rounds")
    return grown, report


def merge_report(dataset, split: str = "alternate", profile_name: str = "default", workers: int | None = None) -> dict:
    """Session 2 as a map from its images alone (``map build --sfm``: pycolmap, arbitrary units) merged
    into session 1's (known poses) by :func:`hierloc.build.merge.merge_maps`, against the map of every frame."""
    from ..build.builder import build_map
    from ..build.merge import merge_maps
    from ..build.sfm import SfmOptions, build_sfm_maps
    from ..config import load_profile
    from ..formats.dataset import dataset_queries
    from ..geometry import pose_error
    from ..machine import machine_description

    map_images, images_dir, queries, gt = dataset_queries(dataset)
    first, second = split_sessions(map_images, split)
    profile = load_profile(profile_name)
    report: dict = {"dataset": str(dataset), "split": split, "session_1": len(first), "session_2": len(second), "mode": "merge-sfm"}
    report["load_1min_before"] = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="hierloc-grow-merge-") as folder:
        folder = Path(folder)
        (folder / "list.txt").write_text("".join(f"{kf.name}\n" for kf in second))
        t0 = time.perf_counter()
        base, _ = build_map(first, profile, workers=workers, progress=False)
        report["session_1_build_s"] = round(time.perf_counter() - t0, 2)
        t0 = time.perf_counter()
        options = SfmOptions(camera=second[0].camera, image_list=str(folder / "list.txt"), work_dir=str(folder / "sfm"), progress=False)
        sfm = build_sfm_maps(images_dir, profile, options)[0].map
        report["sfm_s"] = round(time.perf_counter() - t0, 2)
        report["sfm_keyframes"] = sfm.num_keyframes
        t0 = time.perf_counter()
        merged, merge = merge_maps(base, sfm, images_dir, profile, progress=False)
        report["merge_s"] = round(time.perf_counter() - t0, 2)
        report["merge"] = {k: v for k, v in merge.items() if k != "not_localized"}
        truth = {kf.name: kf.world_from_camera for kf in second}
        position = [
            pose_error(merged.keyframe_world_from_camera[k], truth[merged.keyframe_names[k]])[0]
            for k in range(base.num_keyframes, merged.num_keyframes)
        ]
        report["merged_median_position_error_m"] = float(np.median(position)) if position else None
        full, _ = build_map(map_images, profile, workers=workers, progress=False)
        replays = {label: _replay(m, images_dir, queries, gt, profile, folder, label) for label, m in (("merged", merged), ("full", full))}
    report["queries"] = replays
    recall_merged, recall_full = (replays[label]["recall"] or {} for label in ("merged", "full"))
    report["recall_difference_points"] = {k: round(100 * (recall_merged.get(k, 0) - recall_full.get(k, 0)), 2) for k in sorted(recall_full)}
    report["goals"] = {"recall_within_3_points": all(abs(v) <= 3 for v in report["recall_difference_points"].values())}
    report["load_1min_after"] = os.getloadavg()[0]
    report["machine"] = machine_description()
    return report


def add_parsers(verbs) -> None:
    p = verbs.add_parser("grow", help="a map from session 1 updated with session 2's images (no poses) vs the map of every frame")
    p.add_argument("dataset", help="dataset folder (../shared/data layout)")
    p.add_argument(
        "--split", default="alternate", choices=["alternate", "halves"], help="sessions: even/odd map images, or first/second half"
    )
    p.add_argument("--profile", default="default")
    p.add_argument("--workers", type=int, default=None, help="build and update workers (default: every core)")
    p.add_argument("--min-inliers", type=int, default=50, help="map update's --min-inliers")
    p.add_argument(
        "--frame-interval", type=float, default=None, help="map update's --frame-interval (KITTI at 10 Hz, every 4th frame: 0.4)"
    )
    p.add_argument("--no-map-images", action="store_true", help="update without the map's images (new points from new keyframes alone)")
    p.add_argument(
        "--merge-sfm", action="store_true", help="instead: session 2 built by --sfm (extra [sfm]) and merged into session 1 (map merge)"
    )
    p.add_argument(
        "--keyframe-rule",
        action="store_true",
        help="apply the profile's keyframe rule to session 2 (default: every frame, as the full map)",
    )
    p.add_argument(
        "--adjust",
        default="off",
        help="map update's --adjust (bundle adjustment, extra [sfm]): off (default), rounds, end, or several "
        "comma-separated (off,rounds,end: as many updates of the same session 1, compared)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="time the update and the rebuild this many times in turns; the cost is their ratios' median",
    )
    p.add_argument("--out", default=None, help="write the JSON report here too")
    p.set_defaults(func=cmd_grow)


def cmd_grow(args) -> int:
    from ..atomic import write_json_atomic
    from .options import refuse_ignored

    refuse_ignored(args, "grow")  # --merge-sfm runs no map update: its options are refused
    if args.merge_sfm:
        report = merge_report(args.dataset, args.split, args.profile, args.workers)
        if args.out:
            write_json_atomic(Path(args.out), report)
        print(json.dumps(report, indent=1))
        return 0
    report = grow_report(
        args.dataset,
        args.split,
        args.profile,
        args.workers,
        args.min_inliers,
        args.frame_interval,
        not args.no_map_images,
        args.keyframe_rule,
        args.adjust,
        args.repeats,
    )
    if args.out:
        write_json_atomic(Path(args.out), report)
    print(json.dumps(report, indent=1))
    return 0
