"""The ``hierloc`` command line: its parser (every verb and flag, the defaults recorded for
:mod:`hierloc.options`) and ``main``; the verbs themselves are :mod:`hierloc.cli.commands`. Logs go to
stderr (``--log-level``, ``-v``, ``-q``); what a verb produces to stdout."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from ..log import add_log_arguments
from .commands import (
    cmd_demo,
    cmd_map_build,
    cmd_map_import_colmap,
    cmd_map_import_kapture,
    cmd_map_index,
    cmd_map_info,
    cmd_map_refit_retrieval,
    cmd_map_upgrade,
    cmd_map_verify,
    cmd_map_view,
    cmd_replay,
    cmd_serve,
)
from .run import run_command


def _add_budget_argument(p) -> None:
    """``--budget MS`` of replay and serve (issue 9): one definition, one meaning."""
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        metavar="MS",
        help="frame budget in ms: turns the governor on (default: the profile's governor)",
    )
    p.add_argument(
        "--device",
        default=None,
        help="the device cost model the budget is planned with: a .yaml from hierloc calibrate, or a shipped name "
        "(x86-2core) (default: the profile's governor.device)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hierloc", description=__doc__)
    add_log_arguments(parser)
    verbs = parser.add_subparsers(dest="verb", required=True)
    _add_map_verbs(verbs)
    _add_run_verbs(verbs)
    _add_serve_verb(verbs)
    from ..options import record_defaults

    record_defaults(parser)  # every option's default, so that a mode refuses the options it does not read
    return parser


FREAK_HELP = (
    "also describe every point with FREAK for hierloc evaluate's Direct+FREAK baseline (an evaluation map: "
    "points FREAK cannot describe are dropped)"
)


def _add_map_verbs(verbs) -> None:
    map_parser = verbs.add_parser("map", help="build, import, inspect and verify maps")
    map_verbs = map_parser.add_subparsers(dest="map_verb", required=True)
    _add_map_build_verb(map_verbs)
    _add_map_import_verbs(map_verbs)
    _add_map_upkeep_verbs(map_verbs)


def _add_map_build_verb(map_verbs) -> None:
    from ..build.executors import add_executor_arguments

    p = map_verbs.add_parser(
        "build", help="triangulate a map from images with known poses (COLMAP model, bag, trajectory), or from images alone (--sfm)"
    )
    p.add_argument("--colmap", default=None, help="COLMAP model folder (text or binary) with the keyframe poses")
    p.add_argument("--images", default=None, help="folder the model's image names (or the trajectory's, or --sfm's images) are in")
    p.add_argument("--camera", default=None, help='"PINHOLE W H fx fy cx cy" for every image (bag, trajectory; --sfm: held fixed)')
    p.add_argument("--calibration", default=None, help="OpenCV or ROS YAML calibration instead of --camera")
    p.add_argument(
        "--image-list",
        default=None,
        help="the images to use: TUM rgb.txt-style 'stamp name' lines (--trajectory, when names carry no stamp) or a name per line (--sfm)",
    )
    p.add_argument("--out", required=True, help="map directory to write")
    p.add_argument("--profile", default="default", help="profile name or YAML path (features settings)")
    p.add_argument("--units", default=None, help="units of the poses (default: metres; --sfm: arbitrary unless --align)")
    p.add_argument("--no-retrieval", action="store_true", help="do not compute keyframe global descriptors")
    p.add_argument("--freak", action="store_true", help=FREAK_HELP)
    from ..build.recording import add_bag_arguments, add_trajectory_arguments
    from ..build.sfm import add_arguments as add_sfm_arguments  # light: pycolmap is imported when --sfm runs

    add_bag_arguments(p, poses=True)
    add_trajectory_arguments(p)
    add_sfm_arguments(p)
    add_executor_arguments(p, work=False)
    p.add_argument(
        "--work",
        default=None,
        help="the build's work folder, kept: each finished task's result (a build started again with it redoes only what "
        "is missing); --sfm: the COLMAP database, features and models (default OUT.sfm, for --resume)",
    )
    p.set_defaults(func=cmd_map_build)


def _add_map_import_verbs(map_verbs) -> None:
    from ..build.executors import add_executor_arguments

    p = map_verbs.add_parser("import-colmap", help="convert an existing COLMAP reconstruction with 3D points")
    p.add_argument("sparse", help="COLMAP sparse model folder (cameras, images, points3D)")
    p.add_argument("--database", required=True, help="COLMAP database.db with keypoints and descriptors")
    p.add_argument("--images", required=True, help="image folder")
    p.add_argument("--out", required=True, help="map directory to write")
    p.add_argument("--units", default="unknown", help="units of the reconstruction")
    p.add_argument("--profile", default="default")
    p.add_argument("--no-retrieval", action="store_true")
    p.add_argument("--freak", action="store_true", help=FREAK_HELP)
    p.add_argument(
        "--database-descriptors",
        default="sift",
        choices=["sift", "rootsift"],
        help="what database.db holds: sift (hierloc/OpenCV) or rootsift (COLMAP's own extractor, L1_ROOT)",
    )
    add_executor_arguments(p, work=False)
    p.set_defaults(func=cmd_map_import_colmap)

    p = map_verbs.add_parser("import-kapture", help="triangulate a map from a kapture dataset (rigs, trajectories)")
    p.add_argument("kapture", help="kapture folder (sensors/, sensors/records_data/)")
    p.add_argument("--out", required=True, help="map directory to write")
    p.add_argument("--profile", default="default")
    p.add_argument("--no-retrieval", action="store_true")
    add_executor_arguments(p)
    p.set_defaults(func=cmd_map_import_kapture)


def _add_map_upkeep_verbs(map_verbs) -> None:
    """What is done with a map once built: inspect, check, view, refit, upgrade, index, grow, prune."""
    p = map_verbs.add_parser("info", help="print a map's summary")
    p.add_argument("map")
    p.set_defaults(func=cmd_map_info)

    p = map_verbs.add_parser("verify", help="run the full checks (shapes, ranges, checksums) on a map")
    p.add_argument("map")
    p.set_defaults(func=cmd_map_verify)

    p = map_verbs.add_parser("view", help="one self-contained HTML file: the map's points, keyframes and pose records in 3D (extra [plot])")
    p.add_argument("map")
    p.add_argument(
        "--poses",
        action="extend",
        nargs="+",
        metavar="RECORDS.jsonl",
        help="pose records (serve, replay, evaluate) to draw, one trajectory per file",
    )
    p.add_argument("--truth", default=None, help="queries_gt.txt: the truth of --poses records that carry none (colours them by error)")
    p.add_argument("--max-points", type=int, default=50_000, help="points drawn at most, an even subsample (default 50000)")
    p.add_argument("--color-by", default="track-length", choices=["track-length", "height"], help="what colours the points")
    p.add_argument("--out", required=True, help="VIEW.html to write")
    p.set_defaults(func=cmd_map_view)

    p = map_verbs.add_parser(
        "refit-retrieval", help="fit the keyframe descriptors' PCA again (the profile's whitening) from the map's own descriptors"
    )
    p.add_argument("map")
    p.add_argument("--out", help="write the refitted map here (default: replace MAP, atomically)")
    p.add_argument("--profile", default="default", help="its retrieval section: pca_dim, whitening, whitening_shrinkage")
    p.add_argument("--whitening", type=float, default=None, help="override retrieval.whitening (0 plain PCA .. 1 full)")
    p.add_argument(
        "--images",
        default=None,
        help="the keyframe images' folder (names as the map's keyframes): compute each keyframe's 32x24 thumbnail and store "
        "it with its PCA, for the thumbnail fusion (retrieval.thumbnail_weight, thumbnail_fusion; "
        "a map built before the thumbnails gains them this way)",
    )
    p.set_defaults(func=cmd_map_refit_retrieval)

    p = map_verbs.add_parser("upgrade", help="re-save a map saved by an older hierloc in this hierloc's format version")
    p.add_argument("map")
    p.set_defaults(func=cmd_map_upgrade)

    p = map_verbs.add_parser(
        "index", help="add (or replace) the matching vocabulary of a map (hierloc.localize.match_index; build adds it)"
    )
    p.add_argument("map")
    p.add_argument("--words", type=int, default=256, help="vocabulary size (default: %(default)s; capped at points / 4)")
    p.set_defaults(func=cmd_map_index)
    from ..build.update_cli import add_update_verb  # issue 29: a new session added to a map

    add_update_verb(map_verbs)
    from ..build.merge import add_merge_verb  # issue 29: two maps as one

    add_merge_verb(map_verbs)
    from ..build.prune import add_prune_verb  # issue 29: retiring what changed

    add_prune_verb(map_verbs)


def _add_run_verbs(verbs) -> None:
    p = verbs.add_parser("demo", help="build the built-in synthetic scene's map and localize its second trajectory")
    p.add_argument(
        "--cache",
        default=None,
        help="hierloc cache directory, as $HIERLOC_CACHE: the demo writes into CACHE/demo "
        "(default: $HIERLOC_CACHE, else $XDG_CACHE_HOME/hierloc, else ~/.cache/hierloc)",
    )
    p.add_argument("--profile", default="default")
    p.add_argument("--rebuild", action="store_true", help="regenerate the scene and rebuild its map")
    p.set_defaults(func=cmd_demo)

    p = verbs.add_parser("replay", help="localize recorded images against a map, writing poses and a report")
    p.add_argument("--map", required=True)
    p.add_argument("--images", default=None, help="image folder")
    p.add_argument("--queries", default=None, help="queries_with_intrinsics.txt (name MODEL W H params...)")
    p.add_argument("--camera", default=None, help='one camera for every image: "PINHOLE W H fx fy cx cy"')
    p.add_argument(
        "--gt",
        default=None,
        help="queries_gt.txt (name qw qx qy qz tx ty tz, camera_from_world); with --bag: tf:PARENT:CHILD or topic:/odom",
    )
    p.add_argument("--prior", default=None, choices=["retrieval", "oracle", "all"], help="prior frame source")
    p.add_argument("--profile", default="default")
    p.add_argument("--out", required=True, help="poses.jsonl, one JSON line per query")
    p.add_argument("--report", default=None, help="report.json")
    p.add_argument("--resume", action="store_true", help="skip queries already in --out")
    p.add_argument(
        "--stream",
        action="store_true",
        help="the queries, in the order given, are one camera's stream: track them (hierloc.stream.tracking; "
        "stamps from names that are decimal seconds, else stream.frame_interval_s apart)",
    )
    _add_budget_argument(p)
    from ..build.recording import add_bag_arguments

    add_bag_arguments(p, poses=False)
    p.add_argument(
        "--calibration",
        default=None,
        help="OpenCV or ROS YAML calibration: one camera for every image (with --bag: instead of camera_info)",
    )
    p.add_argument("--out-bag", default=None, help="with --bag: write the poses into a new bag (.bag: ROS 1; else a ROS 2 folder, MCAP)")
    p.add_argument("--out-bag-tf", action="store_true", help="with --out-bag: also /tf, FRAME -> hierloc/camera_optical")
    p.add_argument(
        "--out-tum", default=None, help="with --bag: the localized poses as a TUM trajectory (trajectory.tum) at the image stamps"
    )
    p.set_defaults(func=cmd_replay)

    p = verbs.add_parser("evaluate", help="every localization method on one map and query set: report, trajectories, plots")
    # evaluate lives apart from the per-frame path (runtime/eval/): its arguments come from
    # eval.evaluate and eval.methods alone (their imports are lazy), so `hierloc serve` loads no method.
    from ..eval.evaluate import add_arguments, cmd_evaluate

    add_arguments(p)
    p.set_defaults(func=cmd_evaluate)

    p = verbs.add_parser("calibrate", help="measure this device's per-stage costs and per-setting recall; write a device profile")
    from ..tools.calibrate import add_arguments as add_calibrate_arguments

    add_calibrate_arguments(p)


def _add_serve_verb(verbs) -> None:
    p = verbs.add_parser("serve", help="the robot's service: localize a camera stream or dropped frames (systemd)")
    p.add_argument("--map", required=True)
    p.add_argument(
        "--camera",
        default=None,
        help='the intrinsics of every frame, COLMAP style: "MODEL W H PARAMS..." (e.g. "PINHOLE 640 480 fx fy cx cy"); or --calibration',
    )
    p.add_argument(
        "--calibration", default=None, help="OpenCV YAML calibration (camera_matrix, distortion_coefficients, image_width, image_height)"
    )
    p.add_argument(
        "--source",
        default=None,
        help="/dev/video0, v4l2:0, gst:PIPELINE, a video file, frames/%%06d.png, an image folder, watch:DIR (the drop folder), "
        "or bag:PATH?topic=/camera/image_raw (a ROS bag played at its recorded rate, or --rate)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="Hz to play a video or image sequence at (default: the "
        "video's rate, 10 for images; 0: each frame once the previous was taken)",
    )
    p.add_argument("--loop", action="store_true", help="play a video or image sequence again and again")
    p.add_argument(
        "--output",
        action="append",
        default=None,
        metavar="SPEC",
        help="jsonl:PATH, unix:PATH, udp:HOST:PORT, foxglove:[HOST:]PORT (the live view, extra [live]) or stdout; repeatable",
    )
    p.add_argument("--allow-remote", action="store_true", help="let udp: send to, and foxglove: serve on, a non-loopback address")
    p.add_argument("--watch", default=None, help="drop folder (same as --source watch:DIR); write frames as dotfiles, then rename")
    p.add_argument("--out", default=None, help="poses.jsonl (same as --output jsonl:PATH)")
    p.add_argument("--latest", default=None, help="file replaced atomically with the newest record")
    p.add_argument("--done", default=None, help="drop folder: where processed frames go (default: WATCH/done; not with --delete)")
    p.add_argument("--delete", action="store_true", help="drop folder: delete processed frames instead")
    p.add_argument("--profile", default="default", help="profile name or YAML path (read again on SIGHUP)")
    p.add_argument(
        "--prior",
        default=None,
        choices=["retrieval", "all"],
        help="prior frames: retrieval (the map needs keyframe descriptors) or all keyframes (default: the profile's localizer.prior)",
    )
    _add_budget_argument(p)
    p.add_argument(
        "--stream",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="track the frames as one camera's stream (hierloc.stream.tracking); default: on for cameras and played "
        "sequences when the profile's stream.enabled, off for the drop folder",
    )
    p.add_argument(
        "--odometry",
        default=None,
        metavar="unix:PATH",
        help="the robot's odometry as the stream's motion prediction: a datagram socket hierloc binds (schema: hierloc.serve.odometry)",
    )
    p.add_argument(
        "--initial-pose",
        default=None,
        metavar="POSE",
        help="start tracking from this pose, without retrieval: 16 numbers (4x4 world_from_camera, row-major) or 7 (tx ty tz qw qx qy qz)",
    )
    p.add_argument("--poll", type=float, default=0.02, help="seconds between looks at an empty drop folder")
    p.add_argument("--max-frames", type=int, default=0, help="stop after this many frames (0: never)")
    p.add_argument("--idle-exit", type=float, default=0.0, help="stop after this many idle seconds (0: never)")
    p.set_defaults(func=cmd_serve)


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv)


def console_main() -> None:
    """The ``hierloc`` program. After ``serve`` (its outputs flushed, fsync'ed and closed) the
    process ends without the interpreter's teardown: with numba, OpenCV and onnxruntime loaded
    that takes 1-2 s (measured here under load), and systemd's SIGTERM should end it in 2 s."""
    argv = sys.argv[1:]
    code = main(argv)
    if next((a for a in argv if not a.startswith("-")), None) == "serve":
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):  # None when the program was started with it closed (>&-)
            try:
                if stream is not None:
                    stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    console_main()
