"""``hierloc map update``'s arguments and command (:func:`hierloc.build.update.update_map` does the
work): the session's frames from an image folder or a ROS bag, the new map saved atomically, the
session's counts printed."""

from __future__ import annotations

from pathlib import Path

from ..geometry import Camera
from .update import update_map


def add_update_verb(map_verbs) -> None:
    from .executors import add_executor_arguments

    p = map_verbs.add_parser("update", help="localize a new session's images (no poses) in a map and add them: a new map")
    p.add_argument("map", help="the map to extend (only read)")
    p.add_argument("--images", default=None, help="the session's images, localized in name order as one camera's stream")
    p.add_argument("--bag", default=None, help="or a recording: a ROS 1 .bag or ROS 2 bag folder (extra [ros]), with --image-topic")
    p.add_argument("--image-topic", default=None, help="sensor_msgs/Image or CompressedImage topic of --bag")
    p.add_argument(
        "--camera-info-topic",
        default=None,
        help="sensor_msgs/CameraInfo topic (default: camera_info beside the image topic; not with --camera/--calibration)",
    )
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
        help="seconds between frames whose names carry no time (KITTI: a frame number), for the stream's motion model (and "
        "build.keyframe_max_gap_s); refused with --no-stream where nothing reads it (default: the profile's)",
    )
    p.add_argument("--prefix", default="", help="prefixed to the new keyframes' names (another recording's 000000.png: --prefix drive2/)")
    p.add_argument("--min-inliers", type=int, default=50, help="fewer PnP inliers: the frame is not added (default 50)")
    p.add_argument(
        "--max-rounds",
        type=int,
        default=20,
        help="rounds of localizing the frames not added yet in the grown map (default 20; 1: one pass over the session)",
    )
    p.add_argument(
        "--stop-after-failures",
        type=int,
        default=10,
        help="a round stops after this many frames in a row not localized, the rest left to the next round; a later round "
        "tries again only frames this near a keyframe added since (or covisible with one) (default 10; 0: never stops, any distance; "
        "refused with --max-rounds 1)",
    )
    p.add_argument(
        "--map-images", default=None, help="the map's own images: old keyframes near new ones are matched too (new points with them)"
    )
    p.add_argument(
        "--adjust",
        default="off",
        choices=["off", "rounds", "end"],
        help="bundle adjust the new keyframes and points against the map held fixed (pycolmap, extra [sfm]): "
        "after each round, or once at the end (default off)",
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
    from ..options import map_update_mode, refuse_unread
    from ..stream.replay import replay_profile
    from .executors import executor_options

    if bool(args.images) == bool(args.bag):
        raise ValueError("map update: give the session once: --images DIR or --bag BAG --image-topic T")
    profile = replay_profile(args.profile, args.prior, None)  # its keyframe rule says whether the frames' times count alone
    refuse_unread(args, "map update", map_update_mode(args, profile.build.keyframe_max_gap_s > 0))
    options = executor_options(args)
    if args.min_inliers < 4:
        raise ValueError(f"--min-inliers must be at least 4, got {args.min_inliers}")
    if args.max_rounds < 1 or args.stop_after_failures < 0:
        raise ValueError(f"--max-rounds must be >= 1 and --stop-after-failures >= 0, got {args.max_rounds}, {args.stop_after_failures}")
    if Path(args.out).resolve() == Path(args.map).resolve():
        raise ValueError(f"map update: --out {args.out} is the map itself (MAP is never changed: give a new folder)")
    check_can_save(args.out)
    if args.map_images is not None and not Path(args.map_images).is_dir():
        raise ValueError(f"{args.map_images}: --map-images is not a folder")
    base = Map.load(args.map)
    if args.map_images is not None and not any((Path(args.map_images) / name).is_file() for name in base.keyframe_names):
        raise ValueError(
            f"map update: --map-images {args.map_images} does nothing: it holds none of the {base.num_keyframes} keyframe images "
            f"of {args.map} (by the keyframes' names); refused"
        )
    if args.no_stream:
        profile = profile.replace(stream={"enabled": False})
    if args.frame_interval is not None:
        profile = profile.replace(stream={"frame_interval_s": args.frame_interval})  # checked by the profile's rules
    with tempfile.TemporaryDirectory(prefix="hierloc-update-bag-") as temporary:
        frames, camera, source = _bag_frames(args, Path(temporary)) if args.bag else _folder_frames(args)
        frames = [(args.prefix + name, path) for name, path in frames]
        built, outcomes, stats = update_map(
            base,
            frames,
            camera,
            profile,
            source,
            args.min_inliers,
            args.map_images,
            work_dir=args.work,
            max_rounds=args.max_rounds,
            stop_after_failures=args.stop_after_failures,
            adjust=args.adjust,
            **options,
        )
    built.save(args.out)
    session = built.metadata["sessions"][-1]
    print(f"map written to {args.out}")
    print(f"  frames: {session['frames']}, localized: {session['localized']}, added: {session['added']}, refused: {session['refused']}")
    print(f"  rounds: {len(session['rounds'])}, added per round: {[r['added'] for r in session['rounds']]}")
    print(f"  keyframes: {built.num_keyframes} ({base.num_keyframes} before), points: {built.num_points} ({base.num_points} before)")
    if args.adjust != "off":
        last = next((r["adjust"] for r in reversed(session["rounds"]) if "adjust" in r), {})  # the whole session's
        rms = f"{last.get('rms_before_px')} -> {last.get('rms_after_px')} px ({last.get('rms_kept_px')} px kept)"
        print(
            f"  adjusted: reprojection rms {rms}, {last.get('iterations')} iterations, {last.get('points_dropped', 0)} new points dropped"
        )
    for name in session["not_localized"]:
        reason = next(o.reason for o in outcomes if o.name == name)
        print(f"  not localized: {name}: {reason}")
    return 0
