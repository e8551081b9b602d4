"""The ``hierloc`` command line: one ``cmd_<verb>`` per verb, each calling one entry function of a
stage module. Logs go to stderr (``--log-level``, ``-v``, ``-q``); what a verb produces to stdout."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from .log import add_log_arguments, run_command


def cmd_map_info(args) -> int:
    from .map import Map

    m = Map.load(args.map)  # loading checks every file's sha256
    # what each build stage kept and each rule dropped (hierloc.build), where the map has them
    build_stats = (m.metadata.get("build") or {}).get("stats")
    print(json.dumps({**m.summary(), **({"build_stats": build_stats} if build_stats else {})}, indent=2))
    return 0


def cmd_map_verify(args) -> int:
    from .map import verify_map

    m = verify_map(args.map)
    print(
        f"{args.map}: OK ({m.num_keyframes} keyframes, {m.num_points} points, {m.num_observations} observations; integrity: {m.integrity})"
    )
    return 0


def _print_build_stats(stats: dict, out) -> None:
    """A built map's summary: the command's output (stdout)."""
    print(f"map written to {out}")
    main_keys = ("keyframes", "points", "observations", "mean_track_length", "median_reprojection_error_px", "build_time_s")
    for key in main_keys:
        if key in stats:
            value = stats[key]
            print(f"  {key}: {value:.3f}" if isinstance(value, float) else f"  {key}: {value}")
    extras = {k: v for k, v in stats.items() if k not in main_keys}
    if extras:
        print("  " + ", ".join(f"{k}={v}" for k, v in extras.items()))


def cmd_map_build(args) -> int:
    from .build import build_map_from_colmap
    from .config import load_profile
    from .executors import executor_options
    from .map import check_can_save

    check_can_save(args.out)  # refuse a non-map --out before the build, not after it
    built, stats = build_map_from_colmap(
        args.colmap,
        args.images,
        load_profile(args.profile),
        units=args.units,
        retrieval=not args.no_retrieval,
        work_dir=args.work,
        **executor_options(args),
    )
    built.save(args.out)
    _print_build_stats(stats, args.out)
    return 0


def cmd_map_import_colmap(args) -> int:
    from .config import load_profile
    from .executors import executor_options
    from .import_colmap import import_colmap
    from .map import check_can_save

    check_can_save(args.out)  # refuse a non-map --out before the build, not after it
    built, stats = import_colmap(
        args.sparse,
        args.database,
        args.images,
        load_profile(args.profile),
        units=args.units,
        retrieval=not args.no_retrieval,
        database_descriptors=args.database_descriptors,
        **executor_options(args),
    )
    built.save(args.out)
    _print_build_stats(stats, args.out)
    return 0


def cmd_map_import_kapture(args) -> int:
    from .build import build_map
    from .config import load_profile
    from .executors import executor_options
    from .formats.kapture import read_kapture, resolve_kapture_dir
    from .map import check_can_save

    check_can_save(args.out)  # refuse a non-map --out before the build, not after it
    folder = resolve_kapture_dir(args.kapture, "mapping")
    images = read_kapture(folder)
    built, stats = build_map(
        images, load_profile(args.profile), units="metres", retrieval=not args.no_retrieval, work_dir=args.work, **executor_options(args)
    )
    built.metadata["source"] = {"kapture": str(folder)}
    built.save(args.out)
    _print_build_stats(stats, args.out)
    return 0


def cmd_demo(args) -> int:
    from pathlib import Path

    from .demo import run_demo

    # --cache means what HIERLOC_CACHE means (the hierloc cache root): the demo lives in its demo/.
    cache_dir = Path(args.cache).expanduser() / "demo" if args.cache else None
    report = run_demo(cache_dir, args.profile, rebuild=bool(args.rebuild))
    return 0 if report["localization"]["localized"] > 0 else 1


def cmd_replay(args) -> int:
    from .replay import replay

    if args.camera is not None and args.queries is not None:
        raise ValueError("give --queries (a camera per query) or --camera (one for every image), not both")
    report = replay(
        args.map,
        args.images,
        args.out,
        queries=args.queries,
        camera=args.camera,
        gt=args.gt,
        prior=args.prior,
        profile=args.profile,
        report_path=args.report,
        resume=args.resume,
        budget_ms=args.budget,
    )
    keys = ("queries", "localized", "recall", "median_position_error_m", "budget_ms", "over_budget_fraction")
    summary = {k: report[k] for k in keys if k in report}
    summary["total_ms_p50"] = report["timing_ms"]["total"]["p50"]
    print(json.dumps(summary))
    return 0


def cmd_serve(args) -> int:
    from .service import serve

    return serve(args)


def _add_budget_argument(p) -> None:
    """``--budget MS`` of replay and serve (issue 9): one definition, one meaning."""
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        metavar="MS",
        help="frame budget in ms: turns the governor on (default: the profile's governor)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hierloc", description=__doc__)
    add_log_arguments(parser)
    verbs = parser.add_subparsers(dest="verb", required=True)
    _add_map_verbs(verbs)
    _add_run_verbs(verbs)
    _add_serve_verb(verbs)
    return parser


def _add_map_verbs(verbs) -> None:
    from .executors import add_executor_arguments

    map_parser = verbs.add_parser("map", help="build, import, inspect and verify maps")
    map_verbs = map_parser.add_subparsers(dest="map_verb", required=True)

    p = map_verbs.add_parser("build", help="triangulate a map from images with known poses (COLMAP model)")
    p.add_argument("--colmap", required=True, help="COLMAP model folder (text or binary) with the keyframe poses")
    p.add_argument("--images", required=True, help="folder the model's image names are relative to")
    p.add_argument("--out", required=True, help="map directory to write")
    p.add_argument("--profile", default="default", help="profile name or YAML path (features settings)")
    p.add_argument("--units", default="metres", help="units of the poses (default: metres)")
    p.add_argument("--no-retrieval", action="store_true", help="do not compute keyframe global descriptors")
    add_executor_arguments(p)
    p.set_defaults(func=cmd_map_build)

    p = map_verbs.add_parser("import-colmap", help="convert an existing COLMAP reconstruction with 3D points")
    p.add_argument("sparse", help="COLMAP sparse model folder (cameras, images, points3D)")
    p.add_argument("--database", required=True, help="COLMAP database.db with keypoints and descriptors")
    p.add_argument("--images", required=True, help="image folder")
    p.add_argument("--out", required=True, help="map directory to write")
    p.add_argument("--units", default="unknown", help="units of the reconstruction")
    p.add_argument("--profile", default="default")
    p.add_argument("--no-retrieval", action="store_true")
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

    p = map_verbs.add_parser("info", help="print a map's summary")
    p.add_argument("map")
    p.set_defaults(func=cmd_map_info)

    p = map_verbs.add_parser("verify", help="run the full checks (shapes, ranges, checksums) on a map")
    p.add_argument("map")
    p.set_defaults(func=cmd_map_verify)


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
    p.add_argument("--images", required=True, help="image folder")
    p.add_argument("--queries", default=None, help="queries_with_intrinsics.txt (name MODEL W H params...)")
    p.add_argument("--camera", default=None, help='one camera for every image: "PINHOLE W H fx fy cx cy"')
    p.add_argument("--gt", default=None, help="queries_gt.txt (name qw qx qy qz tx ty tz, camera_from_world)")
    p.add_argument("--prior", default=None, choices=["retrieval", "oracle", "all"], help="prior frame source")
    p.add_argument("--profile", default="default")
    p.add_argument("--out", required=True, help="poses.jsonl, one JSON line per query")
    p.add_argument("--report", default=None, help="report.json")
    p.add_argument("--resume", action="store_true", help="skip queries already in --out")
    _add_budget_argument(p)
    p.set_defaults(func=cmd_replay)

    p = verbs.add_parser("evaluate", help="every localization method on one map and query set: report, trajectories, plots")
    # evaluate lives with the benchmarks (runtime/bench/): its arguments come from bench.evaluate and
    # bench.methods alone (hierloc.bench imports no verb), so `hierloc serve` loads no benchmark.
    from .bench.evaluate import add_arguments, cmd_evaluate

    add_arguments(p)
    p.set_defaults(func=cmd_evaluate)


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
        help="/dev/video0, v4l2:0, gst:PIPELINE, a video file, frames/%%06d.png, an image folder, or watch:DIR (the drop folder)",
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
        "--output", action="append", default=None, metavar="SPEC", help="jsonl:PATH, unix:PATH, udp:HOST:PORT or stdout; repeatable"
    )
    p.add_argument("--allow-remote", action="store_true", help="let udp: send to a non-loopback address")
    p.add_argument("--watch", default=None, help="drop folder (same as --source watch:DIR); write frames as dotfiles, then rename")
    p.add_argument("--out", default=None, help="poses.jsonl (same as --output jsonl:PATH)")
    p.add_argument("--latest", default=None, help="file replaced atomically with the newest record")
    p.add_argument("--done", default=None, help="drop folder: where processed frames go (default: WATCH/done)")
    p.add_argument("--delete", action="store_true", help="drop folder: delete processed frames instead")
    p.add_argument("--profile", default="default", help="profile name or YAML path (read again on SIGHUP)")
    p.add_argument(
        "--prior",
        default=None,
        choices=["retrieval", "all"],
        help="prior frames: retrieval (the map needs keyframe descriptors) or all keyframes (default: the profile's localizer.prior)",
    )
    _add_budget_argument(p)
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
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    console_main()
