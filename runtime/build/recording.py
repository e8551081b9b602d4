"""Maps and replays from what a robot records (issue 20): a ROS bag, or an image folder with a SLAM
trajectory.

* :func:`build_map_from_bag` / :func:`build_map_from_trajectory`: the frames of the stream, with
  their poses, go through the keyframe selection (:mod:`hierloc.build.keyframes`), and the keyframes
  through :func:`hierloc.build.builder.build_map`, the one builder of ``hierloc map build --colmap``: a bag's
  keyframes are decoded (and undistorted) once and written losslessly (PNG) into ``WORK/keyframes``
  (``--work``; a temporary folder without one), so the builder reads exactly the pixels it would read
  from a dataset folder, and a second run or another node of a Ray cluster finds the same images. The manifest keeps
  ``metadata.source`` (the recording, topic, poses) and ``metadata.keyframe_selection`` (every
  frame's decision).
* :func:`replay_bag`: every image of a topic localized, one schema-1 record per image (the replay's
  ``poses.jsonl``), each with ``stamp`` (the image's header stamp, float seconds); ground truth from
  the bag's poses (``--gt tf:map:camera_optical``); the report as ``hierloc replay``'s; optionally
  the poses written back into a new bag (:mod:`hierloc.formats.posebag`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from ..atomic import write_bytes_atomic, write_json_atomic
from ..config import Profile, load_profile
from ..geometry import Camera
from ..images import read_image
from ..log import Progress, get_logger
from ..map import Keyframe
from ..stream.sequence import PoseLog, run_frame
from ..threads import configure_threads
from .keyframes import KeyframeSelector

log = get_logger("recording")


def _select_and_build(frames, profile: Profile, keyframe_of, source: dict, units: str, retrieval: bool, progress: bool, build_options=None):
    """``frames``: the stream's frames in order (each with ``index``, ``name``, ``stamp``,
    ``world_from_camera`` or None, ``problem``); ``keyframe_of(frame, folder)`` -> the chosen frame's
    :class:`hierloc.map.Keyframe` (or raises ValueError: a bad image)."""
    from .builder import build_map

    selector = KeyframeSelector.from_config(profile.build)
    work_dir = (build_options or {}).get("work_dir")
    # With a work folder the keyframe images live in it, so that a second run finds the same
    # images (tasks are keyed by their content) and every node of a Ray cluster can read them.
    with _keyframe_folder(work_dir) as folder:
        keyframes = []
        for frame in frames:
            if frame.problem:
                selector.skip(frame.index, frame.name, frame.stamp, frame.problem.split(":")[0], frame.problem)
                continue
            if not selector.consider(frame.index, frame.name, frame.stamp, frame.world_from_camera):
                continue
            try:
                keyframes.append(keyframe_of(frame, Path(folder)))
            except ValueError as error:
                selector.untake("bad image", str(error))
        counts = selector.counts()
        log.info(f"{source.get('bag') or source.get('images')}: {len(selector.decisions)} frames, {len(keyframes)} keyframes ({counts})")
        if len(keyframes) < 2:
            raise ValueError(
                f"{len(keyframes)} keyframe(s) from {len(selector.decisions)} frames ({counts}): a map needs at least 2 "
                "(lower build.keyframe_min_translation / keyframe_min_rotation_deg, or check the poses)"
            )
        # build_options: build_map's executor (workers, executor, ray_address) and work_dir
        built, stats = build_map(keyframes, profile, units=units, progress=progress, retrieval=retrieval, **(build_options or {}))
    built.metadata["source"] = source
    built.metadata["keyframe_selection"] = selector.record()
    stats.update(frames=len(selector.decisions), frames_not_taken=len(selector.decisions) - len(keyframes))
    return built, stats


@contextlib.contextmanager
def _keyframe_folder(work_dir):
    """WORK/keyframes (kept) with a work folder, else a temporary folder (removed)."""
    if work_dir is None:
        with tempfile.TemporaryDirectory(prefix="hierloc-keyframes-") as folder:
            yield folder
        return
    folder = Path(work_dir) / "keyframes"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"--work {work_dir}: cannot make {folder} ({error.strerror or error})") from None
    yield str(folder)


def build_map_from_bag(
    bag,
    image_topic: str,
    poses: str,
    profile: Profile | str = "default",
    camera_info_topic: str | None = None,
    camera: Camera | None = None,
    max_pose_gap: float = 0.2,
    extrinsics: np.ndarray | None = None,
    units: str = "metres",
    retrieval: bool = True,
    progress: bool = True,
    build_options: dict | None = None,
):
    """A map from a bag's image topic with poses from ``poses`` (``tf:PARENT:CHILD`` or ``topic:/odom``)."""
    from ..formats.rosbag import Bag, BagFrames

    profile = load_profile(profile) if isinstance(profile, (str, os.PathLike)) else profile
    bag = Bag(bag)
    stream = BagFrames(
        bag, image_topic, camera_info_topic, camera, poses, max_pose_gap, extrinsics, profile.features.max_image_pixels, lazy=True
    )

    def keyframe_of(lazy, folder: Path) -> Keyframe:
        frame = stream.decode(lazy)
        if frame.image is None:
            raise ValueError(frame.problem)
        path = folder / frame.name
        ok, data = cv2.imencode(".png", frame.image)  # PNG: lossless, the builder reads these very pixels
        if not ok:
            raise OSError(f"{path}: cannot encode a keyframe image")
        write_bytes_atomic(path, data.tobytes())  # a killed run leaves no torn image in the work folder
        return Keyframe(frame.name, path, lazy.camera, lazy.world_from_camera, lazy.stamp)

    source = {
        "bag": str(bag.path),
        "image_topic": image_topic,
        "camera_info_topic": stream.camera_info_topic,
        "poses": str(stream.poses.spec),
        "max_pose_gap_s": float(max_pose_gap),
        "world_frame": stream.poses.world_frame,
        "camera": stream.camera.to_string(),
    }
    if stream.undistorters:
        source["camera_info"] = stream.undistorters[0][1].source
    built, stats = _select_and_build(stream, profile, keyframe_of, source, units, retrieval, progress, build_options)
    if bag.truncated:
        built.metadata["source"]["truncated"] = bag.truncated
    stats.update({f"bag_{k}": v for k, v in stream.stats.items()})
    return built, stats


def write_bag_images(bag, image_topic: str, folder, every_s: float, camera_info_topic=None, camera=None, max_pixels=None) -> tuple:
    """The images of a bag without poses for structure from motion (``map build --bag ... --sfm``):
    one frame every ``every_s`` seconds of header stamps (a 30 Hz topic must not become 30 images
    a second), decoded and undistorted, written losslessly into ``folder`` as ``<stamp>.png``.
    Returns ``(names, camera, source)``: the undistorted camera every image has (held fixed by the
    mapper) and what was read."""
    from ..formats.rosbag import Bag, BagFrames
    from ..images import DEFAULT_MAX_IMAGE_PIXELS

    bag = Bag(bag)
    stream = BagFrames(bag, image_topic, camera_info_topic, camera, None, max_pixels=max_pixels or DEFAULT_MAX_IMAGE_PIXELS, lazy=True)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names, last, seen = [], None, 0
    for frame in stream:
        seen += 1
        if last is not None and frame.stamp - last < every_s:
            continue
        frame = stream.decode(frame)
        if frame.image is None:
            log.warning(f"{bag.path}: frame {frame.index} skipped ({frame.problem})")
            continue
        name = f"{frame.stamp_ns // 1_000_000:013d}.png"  # millisecond stamps: name order is time order
        path = folder / name
        if not cv2.imwrite(str(path), frame.image):
            raise OSError(f"{path}: cannot write an image")
        names.append(name)
        last = frame.stamp
    source = {"bag": str(bag.path), "image_topic": image_topic, "camera_info_topic": stream.camera_info_topic}
    source.update(frames=seen, images=len(names), every_s=float(every_s), truncated=bag.truncated or None)
    return names, stream.camera, source


def build_map_from_trajectory(
    images_dir,
    trajectory,
    fmt: str,
    camera: Camera,
    profile: Profile | str = "default",
    image_list=None,
    max_pose_gap: float = 0.2,
    units: str = "metres",
    retrieval: bool = True,
    progress: bool = True,
    build_options: dict | None = None,
):
    """A map from an image folder and its TUM or KITTI trajectory (:mod:`hierloc.formats.trajectory`)."""
    from ..formats.trajectory import trajectory_frames

    profile = load_profile(profile) if isinstance(profile, (str, os.PathLike)) else profile
    items = trajectory_frames(images_dir, trajectory, fmt, image_list, max_pose_gap)
    max_pixels = profile.features.max_image_pixels

    def keyframe_of(frame, folder: Path) -> Keyframe:
        image = read_image(frame.path, max_pixels)  # a bad image is one frame not taken, not the end of the build
        if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
            raise ValueError(f"{frame.path}: image is {image.shape[1]}x{image.shape[0]} but the camera says {camera.width}x{camera.height}")
        return Keyframe(frame.name, frame.path, camera, frame.world_from_camera, frame.stamp)

    source = {"images": str(images_dir), "trajectory": str(trajectory), "trajectory_format": fmt, "camera": camera.to_string()}
    if image_list is not None:
        source["image_list"] = str(image_list)
    return _select_and_build(items, profile, keyframe_of, source, units, retrieval, progress, build_options)


# --- replay --------------------------------------------------------------------------------------
def replay_bag(
    map,
    bag,
    image_topic: str,
    out_path,
    camera_info_topic: str | None = None,
    camera: Camera | None = None,
    gt: str | None = None,
    max_pose_gap: float = 0.2,
    extrinsics: np.ndarray | None = None,
    prior: str | None = None,
    profile: Profile | str = "default",
    report_path=None,
    budget_ms: float | None = None,
    device: str | None = None,
    out_bag=None,
    out_bag_tf: bool = False,
    out_tum=None,
    progress: bool = True,
    localizer=None,
    stream: bool = False,
) -> dict:
    """Localize every image of ``image_topic``; ``stream``: the images are one camera's stream,
    tracked (:class:`hierloc.stream.tracking.Tracker`) at their header stamps, and the report gains
    ``stream`` (:func:`hierloc.stream.summary.stream_summary`); ``gt``: the bag's poses (``tf:PARENT:CHILD`` or
    ``topic:/odom`` with ``extrinsics``) as ground truth. Returns the report (also written to
    ``report_path``); ``out_bag``: the poses as ``geometry_msgs/PoseWithCovarianceStamped``;
    ``out_tum``: the localized poses as a TUM trajectory (``trajectory.tum``) at the image stamps."""
    from ..formats.posebag import PoseBagWriter
    from ..formats.rosbag import Bag, BagFrames, PoseSource, PoseSpec
    from ..localize.localizer import Localizer
    from ..localize.priors import oracle_prior_frames
    from ..map import Map
    from ..stream.replay import replay_profile

    _check_bag_replay_files(map, bag, out_path, report_path, out_tum, out_bag, profile, device)
    profile = replay_profile(profile, prior, budget_ms, device)
    prior = profile.localizer.prior
    bag = Bag(bag)
    bag_frames = BagFrames(bag, image_topic, camera_info_topic, camera, None, max_pose_gap, None, profile.features.max_image_pixels)
    truth_source = PoseSource(bag, PoseSpec.parse(gt, "--gt"), max_pose_gap, extrinsics) if gt else None
    if prior == "oracle" and truth_source is None:
        raise ValueError("the oracle prior needs ground truth (--gt tf:PARENT:CHILD)")
    if localizer is None:
        if not isinstance(map, Map):
            map = Map.load(map)
        configure_threads(profile)
        localizer = Localizer(map, profile)
    map = localizer.map
    num_prior = int(localizer.profile.retrieval.num_prior_frames)
    if stream and not getattr(localizer, "tracks", False):
        from ..stream.tracking import Tracker

        localizer = Tracker(localizer)
    writer = (
        PoseBagWriter(out_bag, frame_id=(truth_source.world_frame if truth_source else "") or "map", tf=out_bag_tf) if out_bag else None
    )
    localized = 0
    total = bag_message_count(bag, image_topic)
    bar = Progress(total, "replay", progress)
    try:
        with PoseLog(out_path) as poses:
            for frame in bag_frames:
                truth, truth_why = (None, "")
                if truth_source is not None:
                    truth, truth_why = truth_source.world_from_camera(frame.stamp_ns)
                if frame.image is None:
                    load, problem = None, f"bad input: {frame.problem}"
                elif prior == "oracle" and truth is None:
                    load, problem = None, f"no ground truth for the oracle prior: {truth_why}"
                else:
                    load, problem = (lambda image=frame.image: image), ""
                prior_frames = oracle_prior_frames(map, truth, num_prior) if prior == "oracle" and truth is not None else None
                if stream:  # the header stamp is the stream's clock
                    localize = lambda image, f=frame, p=prior_frames: localizer.localize(image, f.camera, prior_frames=p, stamp=f.stamp)  # noqa: E731
                else:
                    localize = lambda image, f=frame, p=prior_frames: localizer.localize(image, f.camera, prior_frames=p)  # noqa: E731
                record, result = run_frame(
                    localizer, frame.index, frame.name, localize, load, truth, truth_source is not None, frame.stamp, problem
                )  # the header stamp on every record, failed frames too
                poses.write(record)
                if writer is not None:
                    writer.write(record, frame.stamp_ns)
                localized += bool(record["success"])
                last_ms = result.timings["total"] if result is not None else 0.0
                bar.update(note=f"{len(poses.records)}/{total} done, {localized} localized, last {last_ms:.0f} ms")
            records = poses.records
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
    if not records:
        raise ValueError(f"{bag.path}: no image on {image_topic}")
    report = _bag_replay_report(records, localizer, bag, image_topic, gt, truth_source, stream, out_bag, out_tum)
    if report_path is not None:
        write_json_atomic(Path(report_path), report)
    return report


def _check_bag_replay_files(map, bag, out_path, report_path, out_tum, out_bag, profile, device) -> None:
    """Every output of a bag replay against every input and each other, before the bag is opened (issue 28)."""
    from ..stream.replay import check_replay_outputs

    read = [("--bag", Path(bag))] + [(f"--{k}", Path(v)) for k, v in (("profile", profile), ("device", device)) if _is_path(v)]
    check_replay_outputs(Path(out_path), report_path, map, None, read, [("--out-tum", out_tum), ("--out-bag", out_bag)])


def _is_path(value) -> bool:
    """Whether an argument that may be a name (a profile, a device) names an existing file."""
    return isinstance(value, (str, os.PathLike)) and os.path.isfile(value)


def _bag_replay_report(records, localizer, bag, image_topic, gt, truth_source, stream, out_bag, out_tum) -> dict:
    """A bag replay's report from its records (and its TUM trajectory, ``out_tum``)."""
    from ..metrics import build_report
    from ..stream.replay import budget_report

    report = build_report(records, with_ground_truth=truth_source is not None)
    governor = localizer.profile.governor
    report.update(budget_report(records, float(governor.frame_budget_ms) if governor.enabled else None))
    report["source"] = {"bag": str(bag.path), "image_topic": image_topic, "gt": gt, "stamped": sum("stamp" in r for r in records)}
    if truth_source is not None:
        report["source"]["without_truth"] = sum(r.get("truth") is None for r in records)
    if bag.truncated:
        report["source"]["truncated"] = bag.truncated
    if stream:
        from ..stream.summary import stream_summary

        report["stream"] = stream_summary(records)
    if out_bag is not None:
        report["source"]["out_bag"] = str(out_bag)
    if out_tum is not None:  # the localized poses at the images' stamps, as evo reads them
        from ..formats.tum import write_tum

        localized_poses = [(r["stamp"], np.asarray(r["world_from_camera"])) for r in records if r["success"]]
        write_tum(out_tum, localized_poses, comment=f"hierloc replay of {bag.path} {image_topic}; stamps: image header stamps")
    return report


def bag_message_count(bag, topic: str) -> int:
    """The topic's message count from the bag's index (0 when the bag has none: cut short)."""
    if bag._scan is not None:
        return 0
    try:
        with bag._reader() as reader:
            return int(reader.topics[topic].msgcount)
    except Exception:  # only for the progress bar
        return 0


# --- the command line (hierloc map build, hierloc replay) ----------------------------------------
def add_bag_arguments(p, poses: bool) -> None:
    """The options that read a bag, shared by ``map build`` and ``replay``."""
    p.add_argument("--bag", default=None, help="a ROS 1 .bag, or a ROS 2 bag folder (SQLite .db3 or .mcap); extra [ros]")
    p.add_argument("--image-topic", default=None, help="sensor_msgs/Image or CompressedImage topic, e.g. /camera/image_raw")
    p.add_argument(
        "--camera-info-topic",
        default=None,
        help="sensor_msgs/CameraInfo topic (default: camera_info beside the image topic; not with --camera/--calibration)",
    )
    if poses:
        p.add_argument("--poses", default=None, help="tf:PARENT:CHILD (e.g. tf:map:camera_optical) or topic:/odom")
    p.add_argument("--max-pose-gap", type=float, default=0.2, help="seconds: poses are interpolated only between samples this close")
    p.add_argument(
        "--extrinsics", default=None, help="body_from_camera for topic poses: 'x y z qx qy qz qw' or a YAML (translation, rotation)"
    )


def add_trajectory_arguments(p) -> None:
    p.add_argument("--trajectory", default=None, help="with --images: the poses, a TUM or KITTI trajectory (world_from_camera)")
    p.add_argument("--trajectory-format", default=None, choices=["tum", "kitti"])


def _camera_arg(args, required: bool) -> Camera | None:
    from ..formats.intrinsics import camera_from_args

    if not args.camera and not getattr(args, "calibration", None):
        if required:
            raise ValueError('give the intrinsics: --camera "PINHOLE W H fx fy cx cy" or --calibration FILE')
        return None
    return camera_from_args(args.camera, getattr(args, "calibration", None))


def build_from_args(args, profile: Profile):
    """``hierloc map build --bag ...`` or ``--images DIR --trajectory FILE``: (Map, stats)."""
    from ..formats.rosbag import parse_extrinsics

    if args.bag and args.trajectory:
        raise ValueError("give one recording: --bag BAG or --images DIR --trajectory FILE")
    if args.colmap:
        raise ValueError("--colmap builds from a COLMAP model: give it without --bag / --trajectory")
    retrieval = not args.no_retrieval
    from .executors import executor_options

    build_options = {"work_dir": args.work, **executor_options(args)}
    if args.bag:
        if args.images or args.trajectory_format or args.image_list:
            raise ValueError("--bag reads its images from the bag: give it without --images, --trajectory-format or --image-list")
        if not args.image_topic or not args.poses:
            raise ValueError("--bag needs --image-topic TOPIC and --poses tf:PARENT:CHILD (or topic:/odom)")
        return build_map_from_bag(
            args.bag,
            args.image_topic,
            args.poses,
            profile,
            args.camera_info_topic,
            _camera_arg(args, required=False),
            args.max_pose_gap,
            parse_extrinsics(args.extrinsics),
            units=args.units or "metres",
            retrieval=retrieval,
            build_options=build_options,
        )
    if not args.images or not args.trajectory_format:
        raise ValueError("--trajectory needs --images DIR and --trajectory-format tum|kitti")
    if args.image_topic or args.poses or args.camera_info_topic:
        raise ValueError("--image-topic, --poses and --camera-info-topic are for --bag")
    camera = _camera_arg(args, required=True)
    return build_map_from_trajectory(
        args.images,
        args.trajectory,
        args.trajectory_format,
        camera,
        profile,
        args.image_list,
        args.max_pose_gap,
        units=args.units or "metres",
        retrieval=retrieval,
        build_options=build_options,
    )


def replay_from_args(args) -> dict:
    """``hierloc replay --bag BAG --image-topic T ...``."""
    from ..formats.rosbag import parse_extrinsics

    if args.images or args.queries or args.resume:
        raise ValueError("--bag replays the bag's images: give it without --images, --queries or --resume")
    if not args.image_topic:
        raise ValueError("--bag needs --image-topic TOPIC")
    from ..formats.inputs import argument_paths
    from ..stream.replay import check_replay_outputs

    read = [("--bag", Path(args.bag))] + argument_paths(args, ("--calibration", "--extrinsics", "--profile", "--device"))
    check_replay_outputs(Path(args.out), args.report, args.map, None, read, [("--out-tum", args.out_tum), ("--out-bag", args.out_bag)])
    return replay_bag(
        args.map,
        args.bag,
        args.image_topic,
        args.out,
        camera_info_topic=args.camera_info_topic,
        camera=_camera_arg(args, required=False),
        gt=args.gt,
        max_pose_gap=args.max_pose_gap,
        extrinsics=parse_extrinsics(args.extrinsics),
        prior=args.prior,
        profile=args.profile,
        report_path=args.report,
        budget_ms=args.budget,
        device=args.device,
        out_bag=args.out_bag,
        out_bag_tf=args.out_bag_tf,
        out_tum=args.out_tum,
        stream=bool(args.stream),
    )
