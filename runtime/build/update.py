"""``hierloc map update MAP --images DIR --out NEW`` (issue 29): a new session's frames, without
poses, localized against the map by hierloc itself and added to it.

1. The frames (name order) are one camera's stream: :class:`hierloc.stream.tracking.Tracker` around
   :class:`hierloc.localize.localizer.Localizer` (``stream.enabled``; per frame otherwise), so tracking carries
   the session through frames retrieval alone would miss.
2. A frame is confident when it has a pose that the stream calls consistent, or that the next
   frames confirm (a relocalization's first ``stream.confirm - 1`` poses are published unconfirmed;
   they count when the poses after them agree with them by :func:`hierloc.stream.tracking.agrees` up to a
   consistent one), with at least ``--min-inliers`` PnP inliers. The confident frames go through the
   keyframe rule (:class:`hierloc.build.keyframes.KeyframeSelector`, ``build.keyframe_min_*``).
3. Each chosen keyframe's pose is refined on its inliers to the map's points (Levenberg-Marquardt,
   ``cv2.solvePnPRefineLM``); :mod:`hierloc.build.extend` adds them to the map (links to existing points,
   new points triangulated).
4. The new map is saved atomically to ``--out`` (MAP is only read), its manifest's
   ``metadata.sessions`` gaining this session: the recording, when, the counts (frames, localized,
   added, refused) and every frame's decision with its reason; frames it could not localize are
   listed by name, never guessed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..geometry import Camera
from ..log import Progress, get_logger

logger = get_logger("update")


@dataclass
class FrameOutcome:
    index: int
    name: str
    path: Path
    stamp: float
    success: bool = False
    consistent: bool | None = None
    confirmed_later: bool = False
    inliers: int = 0
    reason: str = ""
    world_from_camera: np.ndarray | None = None
    points_2d: np.ndarray | None = None
    points_3d: np.ndarray | None = None
    point_ids: np.ndarray | None = None
    working_camera: Camera | None = None
    decision: str = ""
    detail: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def confident_pose(self) -> bool:
        return self.success and bool(self.consistent or self.confirmed_later)


def localize_session(map, profile, frames: list[tuple[str, Path]], camera: Camera, progress: bool = True) -> list[FrameOutcome]:
    """Each frame of ``[(name, path)]`` localized in order (a tracked stream when ``stream.enabled``)."""
    from ..images import read_image
    from ..localize.localizer import Localizer
    from ..stream.tracking import Tracker, stream_stamp

    localizer = Localizer(map, profile)  # refuses a prior that cannot run, with the reason
    tracker = Tracker(localizer) if profile.stream.enabled else None
    interval = float(profile.stream.frame_interval_s)
    outcomes = []
    bar = Progress(len(frames), "localize", progress)
    try:
        for index, (name, path) in enumerate(frames):
            outcome = FrameOutcome(index, name, Path(path), stream_stamp(name, index, interval))
            outcomes.append(outcome)
            bar.update()
            try:
                image = read_image(path, profile.features.max_image_pixels)
            except ValueError as error:
                outcome.reason = f"bad image: {error}"
                continue
            if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
                outcome.reason = f"bad image: {image.shape[1]}x{image.shape[0]}, the camera says {camera.width}x{camera.height}"
                continue
            result = tracker.localize(image, camera, stamp=outcome.stamp) if tracker else localizer.localize(image, camera)
            outcome.success, outcome.reason, outcome.inliers = bool(result.success), result.reason, int(result.num_inliers)
            outcome.consistent = result.consistent if tracker else True
            if result.success:
                outcome.world_from_camera = np.asarray(result.world_from_camera, dtype=np.float64)
                outcome.points_2d, outcome.points_3d = result.inlier_points_2d, result.inlier_points_3d
                outcome.point_ids, outcome.working_camera = result.inlier_point_ids, result.working_camera
    finally:
        localizer.close()
    confirm_chains(outcomes, profile.stream)
    return outcomes


def confirm_chains(outcomes: list[FrameOutcome], config) -> None:
    """Unconfirmed poses that the following poses agree with, up to a consistent one: a
    relocalization the stream confirmed a few frames later (``confirmed_later``)."""
    from ..stream.motion import StampedPose, agrees

    for start, outcome in enumerate(outcomes):
        if not outcome.success or outcome.consistent:
            continue
        chain = [StampedPose(outcome.stamp, outcome.world_from_camera)]
        for later in outcomes[start + 1 : start + 1 + max(int(config.confirm), 1)]:
            if not later.success or not agrees(later.world_from_camera, later.stamp, chain[-2:], config)[0]:
                break
            if later.consistent:
                outcome.confirmed_later = True
                break
            chain.append(StampedPose(later.stamp, later.world_from_camera))


def choose_keyframes(outcomes: list[FrameOutcome], build_config, min_inliers: int):
    """The keyframe rule over the confident frames; every frame gets its decision and reason."""
    from .keyframes import KeyframeSelector

    selector = KeyframeSelector.from_config(build_config)
    chosen = []
    for o in outcomes:
        if not o.success:
            o.decision, o.detail = "not localized", o.reason
        elif not o.confident_pose:
            o.decision, o.detail = "unconfirmed", "a pose the stream did not confirm"
        elif o.inliers < min_inliers:
            o.decision, o.detail = "few inliers", f"{o.inliers} < --min-inliers {min_inliers}"
        elif selector.consider(o.index, o.name, o.stamp, o.world_from_camera):
            decision = selector.decisions[-1]
            o.decision, o.detail = "added", decision.decision
            chosen.append(o)
            continue
        else:
            o.decision, o.detail = "near", selector.decisions[-1].detail
            continue
        selector.skip(o.index, o.name, o.stamp, o.decision, o.detail)
    return chosen


def refine_pose(outcome: FrameOutcome) -> np.ndarray:
    """world_from_camera refined on the pose's inliers (Levenberg-Marquardt on the reprojection error)."""
    from .extend import refine_on_points

    if outcome.working_camera is None or outcome.points_2d is None:
        return outcome.world_from_camera
    return refine_on_points(outcome.world_from_camera, outcome.points_3d, outcome.points_2d, outcome.working_camera)


def session_record(source: str, outcomes: list[FrameOutcome], chosen, stats: dict) -> dict:
    """What the manifest keeps of a session (``metadata.sessions[-1]``)."""
    refused: dict[str, int] = {}
    for o in outcomes:
        if o.decision not in ("added", "near"):
            refused[o.decision] = refused.get(o.decision, 0) + 1
    return {
        "source": source,
        "when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "frames": len(outcomes),
        "localized": sum(o.success for o in outcomes),
        "confident": sum(o.confident_pose for o in outcomes),
        "added": len(chosen),
        "refused": refused,
        "not_localized": [o.name for o in outcomes if not o.success],
        "stats": {k: v for k, v in stats.items() if isinstance(v, (int, float, str))},
        "frame": {"name": [o.name for o in outcomes], "decision": [o.decision for o in outcomes], "detail": [o.detail for o in outcomes]},
    }


def update_map(
    map,
    frames,
    camera: Camera,
    profile,
    source: str,
    min_inliers: int = 50,
    map_images=None,
    workers: int | None = 1,
    executor="local",
    work_dir=None,
    ray_address=None,
    progress: bool = True,
):
    """(new Map, outcomes, stats): ``frames`` ``[(name, path)]`` localized in ``map`` and added."""
    import tempfile

    from .executors import Executor, make_executor
    from .extend import NewKeyframe, extend_map, refuse_unsupported

    started = time.perf_counter()
    refuse_unsupported(map, map.path)
    if not frames:
        raise ValueError("map update: no frames")
    clash = sorted(set(map.keyframe_names) & {name for name, _ in frames})
    if clash:  # before any work: a session added twice, or images named as the map's
        raise ValueError(
            f"{map.path}: keyframes {clash[:3]} are in the map already (a session added twice? another recording's names: --prefix)"
        )
    outcomes = localize_session(map, profile, frames, camera, progress)
    stats: dict = {"frames": len(outcomes), "localize_s": round(time.perf_counter() - started, 3)}
    chosen = choose_keyframes(outcomes, profile.build, min_inliers)
    if not chosen:
        raise ValueError(f"map update: no frame of {source} was localized confidently in {map.path} ({_refusals(outcomes)})")
    new = []
    for o in chosen:
        refined = refine_pose(o)
        o.extra["refined_shift"] = float(np.linalg.norm(refined[:3, 3] - o.world_from_camera[:3, 3]))
        links = {"link_xy": o.points_2d, "link_point": o.point_ids, "link_camera": o.working_camera, "link_points": o.points_3d}
        new.append(NewKeyframe(o.name, o.path, camera, refined, o.stamp, **links))
    own = not isinstance(executor, Executor)
    runner = make_executor(executor, workers, ray_address, progress=progress) if own else executor
    try:
        with tempfile.TemporaryDirectory(prefix="hierloc-update-") as temporary:
            work = Path(work_dir) if work_dir is not None else Path(temporary)
            work.mkdir(parents=True, exist_ok=True)
            built = extend_map(map, new, profile, runner, work, stats, map_images)
    finally:
        if own:
            runner.close()
    stats["update_time_s"] = round(time.perf_counter() - started, 3)
    sessions = list(built.metadata.get("sessions") or [])
    sessions.append(session_record(source, outcomes, chosen, stats))
    built.metadata["sessions"] = sessions
    return built, outcomes, stats


def _refusals(outcomes) -> str:
    counts: dict[str, int] = {}
    for o in outcomes:
        counts[o.decision] = counts.get(o.decision, 0) + 1
    return ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))


# --- the verb ------------------------------------------------------------------------------------
def add_update_verb(map_verbs) -> None:
    from .executors import add_executor_arguments

    p = map_verbs.add_parser("update", help="localize a new session's images (no poses) in a map and add them: a new map")
    p.add_argument("map", help="the map to extend (only read)")
    p.add_argument("--images", default=None, help="the session's images, localized in name order as one camera's stream")
    p.add_argument("--bag", default=None, help="or a recording: a ROS 1 .bag or ROS 2 bag folder (extra [ros]), with --image-topic")
    p.add_argument("--image-topic", default=None, help="sensor_msgs/Image or CompressedImage topic of --bag")
    p.add_argument("--camera-info-topic", default=None, help="sensor_msgs/CameraInfo topic (default: camera_info beside the image topic)")
    p.add_argument("--bag-every", type=float, default=0.1, help="seconds between the bag's frames taken (default 0.1; 0: every frame)")
    p.add_argument("--camera", default=None, help='"PINHOLE W H fx fy cx cy" of every image')
    p.add_argument("--calibration", default=None, help="OpenCV or ROS YAML calibration instead of --camera")
    p.add_argument("--out", required=True, help="the new map's directory")
    p.add_argument("--profile", default="default", help="profile name or YAML path")
    p.add_argument("--prior", default=None, choices=["retrieval", "all"], help="the prior source (default: the profile's)")
    p.add_argument(
        "--no-stream", action="store_true", help="localize each frame alone (images that are not one camera's sequence); every pose counts"
    )
    p.add_argument(
        "--frame-interval",
        type=float,
        default=None,
        help="seconds between frames whose names carry no time (KITTI: a frame number), for the motion model (default: the profile's)",
    )
    p.add_argument("--prefix", default="", help="prefixed to the new keyframes' names (another recording's 000000.png: --prefix drive2/)")
    p.add_argument("--min-inliers", type=int, default=50, help="fewer PnP inliers: the frame is not added (default 50)")
    p.add_argument(
        "--map-images", default=None, help="the map's own images: old keyframes near new ones are matched too (new points with them)"
    )
    add_executor_arguments(p)
    p.set_defaults(func=cmd_map_update)


def _bag_frames(args, folder: Path) -> tuple[list, Camera, str]:
    """``--bag B --image-topic T``: one frame every ``--bag-every`` seconds, decoded and undistorted
    (:func:`hierloc.build.recording.write_bag_images`) into ``folder``, named by their stamps in seconds
    (``<s>.<ms>.png``) so that the stream's motion model has the recording's times."""
    from .recording import _camera_arg, write_bag_images

    if not args.image_topic:
        raise ValueError("map update --bag: give --image-topic")
    if not args.bag_every >= 0:
        raise ValueError(f"--bag-every must be >= 0, got {args.bag_every}")
    names, camera, source = write_bag_images(
        args.bag, args.image_topic, folder, args.bag_every, args.camera_info_topic, _camera_arg(args, False)
    )
    frames = []
    for name in names:
        stamp_ms = int(Path(name).stem)
        renamed = folder / f"{stamp_ms // 1000}.{stamp_ms % 1000:03d}.png"
        (folder / name).rename(renamed)
        frames.append((renamed.name, renamed))
    if not frames:
        raise ValueError(f"{args.bag}: no image on {args.image_topic}")
    return frames, camera, f"{source['bag']}:{args.image_topic}"


def _folder_frames(args) -> tuple[list, Camera, str]:
    from ..formats.intrinsics import camera_from_args
    from ..stream.replay import list_images

    if not args.camera and not args.calibration:
        raise ValueError('map update: give the intrinsics: --camera "PINHOLE W H fx fy cx cy" or --calibration FILE')
    images = Path(args.images)
    if not images.is_dir():
        raise ValueError(f"{images}: not a folder of images")
    frames = [(name, images / name) for name in list_images(images)]
    if not frames:
        raise ValueError(f"{images}: no images")
    return frames, camera_from_args(args.camera, args.calibration), str(images)


def cmd_map_update(args) -> int:
    import tempfile

    from ..map import Map, check_can_save
    from ..stream.replay import replay_profile
    from .executors import executor_options

    options = executor_options(args)
    if args.min_inliers < 4:
        raise ValueError(f"--min-inliers must be at least 4, got {args.min_inliers}")
    if bool(args.images) == bool(args.bag):
        raise ValueError("map update: give the session once: --images DIR or --bag BAG --image-topic T")
    if Path(args.out).resolve() == Path(args.map).resolve():
        raise ValueError(f"map update: --out {args.out} is the map itself (MAP is never changed: give a new folder)")
    check_can_save(args.out)
    if args.map_images is not None and not Path(args.map_images).is_dir():
        raise ValueError(f"{args.map_images}: --map-images is not a folder")
    base = Map.load(args.map)
    profile = replay_profile(args.profile, args.prior, None)
    if args.no_stream:
        profile = profile.replace(stream={"enabled": False})
    if args.frame_interval is not None:
        profile = profile.replace(stream={"frame_interval_s": args.frame_interval})  # checked by the profile's rules
    with tempfile.TemporaryDirectory(prefix="hierloc-update-bag-") as temporary:
        frames, camera, source = _bag_frames(args, Path(temporary)) if args.bag else _folder_frames(args)
        frames = [(args.prefix + name, path) for name, path in frames]
        built, outcomes, stats = update_map(
            base, frames, camera, profile, source, args.min_inliers, args.map_images, work_dir=args.work, **options
        )
    built.save(args.out)
    session = built.metadata["sessions"][-1]
    print(f"map written to {args.out}")
    print(f"  frames: {session['frames']}, localized: {session['localized']}, added: {session['added']}, refused: {session['refused']}")
    print(f"  keyframes: {built.num_keyframes} ({base.num_keyframes} before), points: {built.num_points} ({base.num_points} before)")
    for name in session["not_localized"]:
        reason = next(o.reason for o in outcomes if o.name == name)
        print(f"  not localized: {name}: {reason}")
    return 0
