"""Which command-line options each mode of a verb reads; any other option given is refused.

A verb with several modes (``map build`` from a COLMAP model, a bag, a trajectory or structure from
motion; ``map update`` from an image folder or a bag, tracked or each frame alone; ``replay`` of a
folder or a bag; ``serve`` from a camera, a played recording or the drop
folder) accepts the options of all of them. An option its mode does not read would be accepted and
ignored: the user believes it took effect. So each mode states what it reads (:data:`READS`), and
:func:`refuse_unread` refuses every other option given a value other than its default, before any
work, with a one-line reason. An option a mode reads may still do nothing with another option (or
another value of one): ``--camera-info-topic`` beside ``--camera``, ``--stop-after-failures`` with
``--max-rounds 1``; :data:`NEEDS` names each such case, refused the same way. ``tests/house/test_options.py``
checks that the table names every option the parser has, and that each refusal happens.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

#: options of every verb, never refused (logging)
ALWAYS = frozenset({"log_level", "verbose", "quiet"})

_BUILD = {"out", "profile", "units", "no_retrieval", "freak"}
_EXECUTORS = {"workers", "executor", "ray_address", "work"}
_SFM = {
    "sfm",
    "single_camera",
    "camera_per_image",
    "sequential",
    "retrieval_pairs",
    "exhaustive_max",
    "min_pair_matches",
    "max_images",
    "resume",
    "align",
    "align_max_error",
    "all_models",
    "work",
}
_REPLAY = {"map", "gt", "prior", "profile", "out", "report", "stream", "budget", "device", "camera", "calibration"}
_SERVE = {
    "map",
    "camera",
    "calibration",
    "output",
    "allow_remote",
    "out",
    "latest",
    "profile",
    "prior",
    "budget",
    "device",
    "stream",
    "odometry",
    "initial_pose",
    "max_frames",
    "idle_exit",
}

_UPDATE = {
    "out",
    "profile",
    "prior",
    "camera",
    "calibration",
    "no_stream",
    "frame_interval",
    "prefix",
    "min_inliers",
    "max_rounds",
    "stop_after_failures",
    "map_images",
    "adjust",
    *_EXECUTORS,
}
_UPDATE_BAG = {"bag", "image_topic", "camera_info_topic", "bag_every"}

#: (verb, mode) -> the options (argparse ``dest``) that mode reads
READS: dict[tuple[str, str], frozenset[str]] = {
    ("map build", "--colmap"): frozenset(_BUILD | _EXECUTORS | {"colmap", "images"}),
    ("map build", "--bag"): frozenset(
        _BUILD | _EXECUTORS | {"bag", "image_topic", "camera_info_topic", "poses", "max_pose_gap", "extrinsics", "camera", "calibration"}
    ),
    ("map build", "--trajectory"): frozenset(
        _BUILD | _EXECUTORS | {"images", "trajectory", "trajectory_format", "camera", "calibration", "image_list", "max_pose_gap"}
    ),
    ("map build", "--images --sfm"): frozenset(_BUILD | _SFM | {"images", "image_list", "camera", "calibration"}),
    ("map build", "--bag --sfm"): frozenset(
        _BUILD | _SFM | {"bag", "image_topic", "camera_info_topic", "sfm_every", "camera", "calibration"}
    ),
    ("replay", "--images"): frozenset(_REPLAY | {"images", "queries", "resume"}),
    ("replay", "--bag"): frozenset(
        _REPLAY | {"bag", "image_topic", "camera_info_topic", "max_pose_gap", "extrinsics", "out_bag", "out_bag_tf", "out_tum"}
    ),
    ("serve", "from a camera"): frozenset(_SERVE | {"source"}),
    ("serve", "from a played recording"): frozenset(_SERVE | {"source", "rate", "loop"}),
    ("serve", "from the drop folder"): frozenset(_SERVE | {"source", "watch", "done", "delete", "poll"}),
    ("map update", "--images"): frozenset(_UPDATE | {"images"}),
    # each frame alone: the frame interval was the stream's motion model's (map_update_mode: unless the keyframe rule's time gap)
    ("map update", "--images --no-stream"): frozenset(_UPDATE - {"frame_interval"} | {"images"}),
    ("map update", "--bag"): frozenset(_UPDATE | _UPDATE_BAG),
    ("map update", "--bag --no-stream"): frozenset(_UPDATE - {"frame_interval"} | _UPDATE_BAG),  # a bag's frames carry their stamps
}

#: why a mode does not read an option, where the plain "does nothing here" is not enough: (verb, option),
#: or (verb, mode, option) for one mode's reason
REASONS: dict[tuple, str] = {
    ("map build", "workers"): "the reconstruction runs in this process (pycolmap uses every core itself)",
    ("map build", "executor"): "the reconstruction runs in this process (pycolmap uses every core itself)",
    ("map build", "ray_address"): "the reconstruction runs in this process (pycolmap uses every core itself)",
    ("replay", "out_tum"): "a TUM trajectory needs the frames' stamps, which a bag has; a folder replay's poses are in --out",
    ("serve", "rate"): "a camera delivers at its own rate",
    ("serve", "loop"): "a camera does not end",
    ("map update", "bag_every"): "an option of a --bag's frames",
    ("map update", "image_topic"): "an option of a --bag's frames",
    ("map update", "camera_info_topic"): "an option of a --bag's frames",
    ("map update", "--images --no-stream", "frame_interval"): (
        "each frame is localized alone: the interval was the stream's motion model's (and build.keyframe_max_gap_s's, which is off)"
    ),
    ("map update", "--bag --no-stream", "frame_interval"): "each frame is localized alone, and a bag's frames carry their stamps",
}


def _fixed_camera(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "camera", None) or getattr(args, "calibration", None))


_CAMERA_INFO = (_fixed_camera, "with --camera or --calibration: the bag's camera_info is not read")
_RAY_WORKERS = (lambda a: bool(a.ray_address), "with --ray-address: the tasks take the cluster's CPUs, as many as it has")

#: (verb, option) -> (whether the options given leave it nothing to do, "with ...: why"): an option its
#: mode reads that does something only with another option, or another value of one; refused as
#: :func:`refuse_unread` refuses an unread one
NEEDS: dict[tuple[str, str], tuple[Callable[[argparse.Namespace], bool], str]] = {
    ("map build", "camera_info_topic"): _CAMERA_INFO,
    ("map build", "workers"): _RAY_WORKERS,
    ("map build", "units"): (
        lambda a: a.sfm and not a.align,
        "with --sfm and no --align: an unaligned reconstruction's units are arbitrary",
    ),
    ("map build", "align_max_error"): (lambda a: not a.align, "without --align: nothing is aligned"),
    ("map import-colmap", "workers"): _RAY_WORKERS,
    ("map import-kapture", "workers"): _RAY_WORKERS,
    ("map update", "camera_info_topic"): _CAMERA_INFO,
    ("map update", "workers"): _RAY_WORKERS,
    ("map update", "stop_after_failures"): (
        lambda a: a.max_rounds == 1,
        "with --max-rounds 1: it ends a later round early (the first goes through the whole session)",
    ),
    ("map view", "truth"): (lambda a: not a.poses, "without --poses: it is the truth of pose records"),
    ("map view", "color_by"): (lambda a: a.max_points == 0, "with --max-points 0: no point is drawn"),
    ("replay", "camera_info_topic"): _CAMERA_INFO,
    ("replay", "out_bag_tf"): (lambda a: not a.out_bag, "without --out-bag: there is no bag to write /tf into"),
    ("replay", "extrinsics"): (lambda a: not a.gt, "without --gt: the bag's poses are read only as the ground truth"),
    ("replay", "max_pose_gap"): (lambda a: not a.gt, "without --gt: the bag's poses are read only as the ground truth"),
    ("serve", "done"): (lambda a: a.delete, "with --delete: processed frames are deleted, not moved"),
}


def record_defaults(parser: argparse.ArgumentParser) -> None:
    """Keep every option's default on the namespace the parser returns (``option_defaults``), for
    :func:`given_options`; on every verb below ``parser`` too."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for verb in dict.fromkeys(action.choices.values()):
                record_defaults(verb)
    defaults = {
        a.dest: (a.default, max(a.option_strings, key=len))
        for a in parser._actions
        if a.option_strings and a.dest not in ALWAYS and a.dest != "help" and a.default is not argparse.SUPPRESS
    }
    if not any(isinstance(a, argparse._SubParsersAction) for a in parser._actions):
        parser.set_defaults(option_defaults=defaults)


def given_options(args: argparse.Namespace) -> dict[str, str]:
    """``{dest: flag}`` of every option given a value other than its default."""
    defaults = getattr(args, "option_defaults", {})
    return {dest: flag for dest, (default, flag) in defaults.items() if getattr(args, dest, default) != default}


def refuse_unread(args: argparse.Namespace, verb: str, mode: str | None = None) -> None:
    """ValueError naming every option given that ``verb``'s ``mode`` does not read (``mode`` None: a
    verb of one mode, which reads every option it has), else the first option given that the others
    given leave nothing to do (:data:`NEEDS`)."""
    given = given_options(args)
    where = f"{verb} {mode}" if mode else verb
    reads = READS[(verb, mode)] | ALWAYS if mode else None
    unread = {dest: flag for dest, flag in given.items() if reads is not None and dest not in reads}
    if unread:
        reasons = {REASONS.get((verb, mode, dest), REASONS.get((verb, dest))) for dest in unread} - {None}
        why = f": {reasons.pop()}" if len(reasons) == 1 else ""
        flags = ", ".join(sorted(unread.values()))
        raise ValueError(f"{where}: {flags} {'does' if len(unread) == 1 else 'do'} nothing here{why}; refused")
    for dest, flag in sorted(given.items(), key=lambda item: item[1]):
        idle, why = NEEDS.get((verb, dest), (None, ""))
        if idle is not None and idle(args):
            raise ValueError(f"{where}: {flag} does nothing {why}; refused")


def serve_mode(args: argparse.Namespace) -> str:
    """The :data:`READS` mode of ``hierloc serve``'s frames."""
    source = args.source or ""
    if args.watch or source.startswith("watch:"):
        return "from the drop folder"
    if source.startswith(("gst:", "v4l2:", "/dev/video")):
        return "from a camera"
    return "from a played recording"


def replay_mode(args: argparse.Namespace) -> str:
    """The :data:`READS` mode of ``hierloc replay``."""
    return "--bag" if args.bag else "--images"


def map_update_mode(args: argparse.Namespace, keyframe_gap: bool = False) -> str:
    """The :data:`READS` mode of ``hierloc map update``. ``keyframe_gap``: the profile's keyframe rule
    has a time gap (``build.keyframe_max_gap_s`` > 0), which takes the frames' times, so that without the
    stream ``--frame-interval`` still spaces an image folder's frames whose names carry no time."""
    source = "--bag" if args.bag else "--images"
    return f"{source} --no-stream" if args.no_stream and (args.bag or not keyframe_gap) else source


def map_build_mode(args: argparse.Namespace) -> str:
    """The :data:`READS` mode of ``hierloc map build`` (the checks of each builder name a missing input)."""
    if args.sfm:
        return "--bag --sfm" if args.bag else "--images --sfm"
    if args.bag:
        return "--bag"
    if args.trajectory:
        return "--trajectory"
    return "--colmap"
