"""``hierloc-bench recording DATASET``: maps and replays from ROS bags against the dataset-folder path
(issue 20), on the same frames in the same run.

1. The dataset's map images become a ROS 2 bag (``--map-kind``, MCAP by default) and its queries a
   ROS 1 bag (``--replay-kind``) of the same drive: each image with its camera_info, tf
   ``map -> base_link`` at the image stamps and a static ``base_link -> camera_optical``; stamps from
   the names (TUM) or the frame number at 10 Hz (KITTI).
2. The map built from the bag (``hierloc map build --bag``: keyframes chosen from the stream) beside
   the map built from the dataset folder's COLMAP model: keyframes, points, the largest point
   difference.
3. The replay of the query bag (``--gt tf:map:camera_optical``) beside the folder replay
   (``queries_with_intrinsics.txt``, ``queries_gt.txt``), each against its own map: recall, every
   record stamped.
4. Reading cost, frame by frame interleaved: reading the next image from the bag (deserialising and
   decoding) and reading the same image's file, each against one frame's whole time (read +
   localize), medians.
5. Memory over a long bag (``--soak-messages`` images): the process's RSS while the bag is streamed.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

STEPS = ("maps", "replay", "reading", "memory")  # --steps, in the order they run


def add_parsers(verbs) -> None:
    p = verbs.add_parser("recording", help="maps and replays from ROS bags vs the dataset-folder path (issue 20)")
    p.add_argument("dataset", help="a dataset folder (../shared/data layout)")
    p.add_argument("--map-kind", default="mcap", choices=["mcap", "sqlite3", "ros1"], help="the map bag's format")
    p.add_argument("--replay-kind", default="ros1", choices=["mcap", "sqlite3", "ros1"], help="the query bag's format")
    p.add_argument("--compressed", action="store_true", help="images as CompressedImage (the files' bytes) instead of raw mono8")
    p.add_argument("--prior", default="retrieval", choices=["retrieval", "all"])
    p.add_argument("--profile", default="default")
    p.add_argument("--soak-messages", type=int, default=10_000, help="images in the memory bag (0: skip)")
    p.add_argument(
        "--steps",
        default="maps,replay,reading,memory",
        help="comma-separated: maps, replay, reading, memory (replay and reading without maps: those of an earlier run's --work)",
    )
    p.add_argument("--work", default=None, help="folder for the bags and maps (default: a temporary one)")
    p.add_argument("--out", default=None, help="also write the report here")
    p.set_defaults(func=cmd_recording)


def frame_stamp(name: str) -> int:
    """ns: a TUM name's stamp, or a KITTI frame number at 10 Hz (from 100 s)."""
    from ..formats.trajectory import stamp_from_name

    stem = Path(name).stem
    if stem.isdigit():
        return 100 * 10**9 + int(stem) * 10**8
    stamp = stamp_from_name(name)
    if stamp is None:
        raise ValueError(f"{name}: no stamp in the name and not a frame number")
    return int(round(stamp * 1e9))


def _recall(report: dict) -> dict:
    return {k: report.get(k) for k in ("queries", "localized", "recall", "median_position_error_m")}


def cmd_recording(args) -> int:
    from ..formats.bagwriter import write_drive
    from ..formats.colmap import read_model
    from ..formats.queries import load_dataset_queries, load_queries_gt
    from ..geometry import pose_matrix, qvec_to_rotmat
    from ..machine import machine_description
    from .options import refuse_ignored

    steps = set(args.steps.split(","))
    if steps - set(STEPS):
        raise ValueError(f"--steps {args.steps!r}: comma-separated steps of {', '.join(STEPS)}")
    if steps & {"replay", "reading"} and "maps" not in steps and not args.work:
        raise ValueError(f"--steps {args.steps}: replay and reading use the maps of an earlier run's --work: give it, or the step maps")
    refuse_ignored(args, "recording")
    dataset = Path(args.dataset)
    model = read_model(dataset / "map")
    images = dataset / "images"
    map_frames = sorted(
        ((images / im.name, im.world_from_camera, model.cameras[im.camera_id], frame_stamp(im.name)) for im in model.images.values()),
        key=lambda f: f[3],
    )
    queries = load_dataset_queries(dataset / "queries_with_intrinsics.txt")
    gt = load_queries_gt(dataset / "queries_gt.txt")
    query_frames = sorted(((images / n, gt[n], c, frame_stamp(n)) for n, c in queries), key=lambda f: f[3])
    body_from_camera = pose_matrix(qvec_to_rotmat([0.5, -0.5, 0.5, -0.5]), [0.1, 0.0, 1.2])  # optical in a body x forward, z up
    work_holder = None
    if args.work:
        work = Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
    else:
        work_holder = tempfile.TemporaryDirectory(prefix="hierloc-bench-recording-")
        work = Path(work_holder.name)
    topic = "/cam/image_raw"
    image_topic = topic + "/compressed" if args.compressed else topic
    report: dict = {
        "benchmark": "recording",
        "dataset": dataset.name,
        "machine": machine_description(),
        "load_1min_start": os.getloadavg()[0],
        "images": "CompressedImage (the files' bytes)" if args.compressed else "raw mono8",
    }
    try:
        suffix = "_compressed" if args.compressed else ""
        map_bag = work / (f"map{suffix}.bag" if args.map_kind == "ros1" else f"map{suffix}_bag")
        query_bag = work / (f"queries{suffix}.bag" if args.replay_kind == "ros1" else f"queries{suffix}_bag")
        bags = {}  # the bags a step reads
        if "maps" in steps:
            bags["map"] = (map_bag, map_frames, args.map_kind)
        if steps & {"replay", "reading"}:
            bags["queries"] = (query_bag, query_frames, args.replay_kind)
        for path, frames, kind in bags.values():
            if not path.exists():
                write_drive(path, kind, frames, body_from_camera, compressed=args.compressed, topic=topic)
        report["bags"] = {name: f"{kind}, {len(frames)} images" for name, (_, frames, kind) in bags.items()}
        if "maps" in steps:
            report["maps"] = _maps(args, dataset, map_bag, image_topic, work)
        if "replay" in steps:
            report["replay"] = _replays(args, dataset, query_bag, image_topic, work)
        if "reading" in steps:
            report["reading"] = _reading_cost(args, query_bag, image_topic, query_frames, work)
        if "memory" in steps and args.soak_messages > 0:
            report["memory"] = _memory(work, args.soak_messages, map_frames[0])
    finally:
        if work_holder is not None:
            work_holder.cleanup()
    report["load_1min_end"] = os.getloadavg()[0]
    text = json.dumps(report, indent=1)
    if args.out:
        from ..atomic import write_text_atomic

        write_text_atomic(args.out, text + "\n")
    print(text)
    return 0


def _maps(args, dataset: Path, map_bag: Path, image_topic: str, work: Path) -> dict:
    from ..build.builder import build_map_from_colmap
    from ..build.recording import build_map_from_bag
    from ..config import load_profile

    profile = load_profile(args.profile)
    started = time.perf_counter()
    bag_map, _ = build_map_from_bag(map_bag, image_topic, "tf:map:camera_optical", profile, progress=False)
    bag_s = time.perf_counter() - started
    started = time.perf_counter()
    folder_map, _ = build_map_from_colmap(dataset / "map", dataset / "images", profile, progress=False)
    folder_s = time.perf_counter() - started
    for name, built in (("bag_map", bag_map), ("folder_map", folder_map)):
        if (work / name).exists():
            import shutil

            shutil.rmtree(work / name)
        built.save(work / name)
    same = bag_map.num_keyframes == folder_map.num_keyframes and bag_map.num_points == folder_map.num_points
    result = {
        "bag": {"keyframes": bag_map.num_keyframes, "points": bag_map.num_points, "build_s": round(bag_s, 1)},
        "folder": {"keyframes": folder_map.num_keyframes, "points": folder_map.num_points, "build_s": round(folder_s, 1)},
        "keyframe_selection": bag_map.metadata["keyframe_selection"]["counts"],
    }
    if same:
        result["max_point_difference"] = float(np.abs(np.asarray(bag_map.points_xyz) - np.asarray(folder_map.points_xyz)).max(initial=0))
        result["max_keyframe_pose_difference"] = float(
            np.abs(np.asarray(bag_map.keyframe_world_from_camera) - np.asarray(folder_map.keyframe_world_from_camera)).max()
        )
    return result


def _replays(args, dataset: Path, query_bag: Path, image_topic: str, work: Path) -> dict:
    from ..build.recording import replay_bag
    from ..stream.replay import replay

    bag = replay_bag(
        work / "bag_map", query_bag, image_topic, work / "bag_poses.jsonl", gt="tf:map:camera_optical",
        prior=args.prior, profile=args.profile, progress=False,
    )  # fmt: skip
    folder = replay(
        work / "folder_map", dataset / "images", work / "folder_poses.jsonl", queries=dataset / "queries_with_intrinsics.txt",
        gt=dataset / "queries_gt.txt", prior=args.prior, profile=args.profile, progress=False,
    )  # fmt: skip
    records = [json.loads(line) for line in (work / "bag_poses.jsonl").read_text().splitlines()]
    return {
        "bag": {
            **_recall(bag),
            "stamped": sum(isinstance(r.get("stamp"), float) for r in records),
            "total_ms_p50": bag["timing_ms"]["total"]["p50"],
        },
        "folder": {**_recall(folder), "total_ms_p50": folder["timing_ms"]["total"]["p50"]},
    }


def _reading_cost(args, query_bag: Path, image_topic: str, query_frames, work: Path) -> dict:
    """Per frame, interleaved: the bag's next image (read, deserialised, decoded) and the same
    image's file (read, decoded); then one localization of it (the frame's rest)."""
    from ..config import load_profile
    from ..formats.rosbag import BagFrames
    from ..images import read_image
    from ..localize.localizer import Localizer
    from ..map import Map
    from ..threads import configure_threads

    profile = load_profile(args.profile).replace(localizer={"prior": args.prior})
    configure_threads(profile)
    localizer = Localizer(Map.load(work / "folder_map"), profile)
    stream = iter(BagFrames(query_bag, image_topic))
    bag_ms, file_ms, localize_ms, identical = [], [], [], 0
    for path, _, camera, _ in query_frames:
        t0 = time.perf_counter()
        frame = next(stream)
        t1 = time.perf_counter()
        image = read_image(path)
        t2 = time.perf_counter()
        localizer.localize(image, camera)
        t3 = time.perf_counter()
        bag_ms.append((t1 - t0) * 1e3)
        file_ms.append((t2 - t1) * 1e3)
        localize_ms.append((t3 - t2) * 1e3)
        identical += bool(np.array_equal(frame.image, image))
    bag, file, rest = float(np.median(bag_ms)), float(np.median(file_ms)), float(np.median(localize_ms))
    return {
        "frames": len(bag_ms),
        "identical_images": identical,
        "bag_read_ms_p50": round(bag, 2),
        "file_read_ms_p50": round(file, 2),
        "localize_ms_p50": round(rest, 1),
        "folder_frame_ms_p50": round(file + rest, 1),
        "bag_overhead_of_folder_frame": round((bag - file) / (file + rest), 4),
    }


def _memory(work: Path, count: int, frame) -> dict:
    """RSS while ``count`` images (a dataset image, resized to 320 px wide) are streamed from an MCAP bag."""
    import cv2
    import psutil

    from ..formats.bagwriter import BagWriter
    from ..formats.rosbag import BagFrames
    from ..images import read_image

    image = read_image(frame[0])
    image = cv2.resize(image, (320, int(round(320 * image.shape[0] / image.shape[1]))))
    path = work / "long_bag"
    if not path.exists():
        writer = BagWriter(path, "mcap")
        height, width = image.shape
        writer.camera_info("/cam/camera_info", 0, width, height, [[200, 0, width / 2], [0, 200, height / 2], [0, 0, 1]])
        for i in range(count):
            writer.image("/cam/image_raw", 10**9 + i * 33_333_333, np.roll(image, i, axis=1))
        writer.close()
    process = psutil.Process()
    samples = []
    for i, _ in enumerate(BagFrames(path, "/cam/image_raw")):
        if i % 500 == 0:
            samples.append(process.memory_info().rss / 2**20)
    samples.append(process.memory_info().rss / 2**20)
    size = sum(f.stat().st_size for f in path.iterdir()) / 2**20
    return {
        "messages": count,
        "bag_mb": round(size, 1),
        "rss_mb_at_start": round(samples[0], 1),
        "rss_mb_after_1000": round(samples[2], 1) if len(samples) > 2 else None,
        "rss_mb_at_end": round(samples[-1], 1),
        "rss_mb_max": round(max(samples), 1),
    }
