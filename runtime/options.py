"""Which command-line options each mode of a verb reads; any other option given is refused.

A verb with several modes (``map build`` from a COLMAP model, a bag, a trajectory or structure from
motion; ``replay`` of a folder or a bag; ``serve`` from a camera, a played recording or the drop
folder) accepts the options of all of them. An option its mode does not read would be accepted and
ignored: the user believes it took effect. So each mode states what it reads (:data:`READS`), and
:func:`refuse_unread` refuses every other option given a value other than its default, before any
work, with a one-line reason. ``tests/house/test_options.py`` checks that the table names every option
the parser has, and that each refusal happens.
"""

from __future__ import annotations

import argparse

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
}

#: why a mode does not read an option, where the plain "does nothing here" is not enough
REASONS = {
    ("map build", "workers"): "the reconstruction runs in this process (pycolmap uses every core itself)",
    ("map build", "executor"): "the reconstruction runs in this process (pycolmap uses every core itself)",
    ("map build", "ray_address"): "the reconstruction runs in this process (pycolmap uses every core itself)",
    ("replay", "out_tum"): "a TUM trajectory needs the frames' stamps, which a bag has; a folder replay's poses are in --out",
    ("serve", "rate"): "a camera delivers at its own rate",
    ("serve", "loop"): "a camera does not end",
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


def refuse_unread(args: argparse.Namespace, verb: str, mode: str) -> None:
    """ValueError naming every option given that ``verb``'s ``mode`` does not read."""
    reads = READS[(verb, mode)] | ALWAYS
    unread = {dest: flag for dest, flag in given_options(args).items() if dest not in reads}
    if not unread:
        return
    reasons = {REASONS.get((verb, dest)) for dest in unread} - {None}
    why = f": {reasons.pop()}" if len(reasons) == 1 else ""
    flags = ", ".join(sorted(unread.values()))
    raise ValueError(f"{verb} {mode}: {flags} {'does' if len(unread) == 1 else 'do'} nothing here{why}; refused")


def serve_mode(args: argparse.Namespace) -> str:
    """The :data:`READS` mode of ``hierloc serve``'s frames."""
    source = args.source or ""
    if args.watch or source.startswith("watch:"):
        return "from the drop folder"
    if source.startswith(("gst:", "v4l2:", "/dev/video")):
        return "from a camera"
    return "from a played recording"


def map_build_mode(args: argparse.Namespace) -> str:
    """The :data:`READS` mode of ``hierloc map build`` (the checks of each builder name a missing input)."""
    if args.sfm:
        return "--bag --sfm" if args.bag else "--images --sfm"
    if args.bag:
        return "--bag"
    if args.trajectory:
        return "--trajectory"
    return "--colmap"
