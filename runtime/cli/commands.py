"""The ``hierloc`` verbs: one ``cmd_<verb>`` per verb, each calling one entry function of a stage
module (imported inside it, so that a verb loads only what it runs). Logs go to stderr; what a verb
produces to stdout."""

from __future__ import annotations

import json
import logging

MAP_VERB_INPUTS = (
    "--images", "--colmap", "--bag", "--trajectory", "--image-list", "--calibration", "--align", "--extrinsics",
    "--profile", "--sparse", "--database", "--kapture",
)  # fmt: skip


def check_map_verb_outputs(args) -> None:
    """``map build`` / ``import-*``: the map (``--out``) and the work folder (``--work``; ``--sfm``'s
    default ``OUT.sfm``) against every input and each other, before any work (issue 28)."""
    from pathlib import Path

    from ..build.executors import check_options
    from ..formats import inputs

    if hasattr(args, "executor"):  # the flags' own ranges come first (--workers 0 is a flag's problem)
        check_options(args.executor, args.workers, args.ray_address)
    out = Path(args.out)
    work = getattr(args, "work", None)
    if work is None and getattr(args, "sfm", False):
        work = out.parent / f"{out.name}.sfm"
    outputs = [("--out", out)] + ([("--work", Path(work))] if work is not None else [])
    inputs.check_outputs(outputs, inputs.argument_paths(args, MAP_VERB_INPUTS), open_folders=("--images",))


def cmd_map_info(args) -> int:
    from ..map import Map

    m = Map.load(args.map)  # loading checks every file's sha256
    from ..build.sfm import info_lines, info_summary  # an SfM map: unscaled units, images that did not register

    for line in info_lines(m):
        logging.getLogger("hierloc").warning("%s", line)
    # what each build stage kept and each rule dropped (hierloc.build.builder), where the map has them
    build_stats = (m.metadata.get("build") or {}).get("stats")
    summary = m.summary()
    selection = m.metadata.get("keyframe_selection")
    if isinstance(selection, dict):  # a recording's map (issue 20); each frame's decision stays in the manifest
        summary["source"] = m.metadata.get("source")
        summary["keyframe_selection"] = {k: v for k, v in selection.items() if not isinstance(v, list)}
    sfm = info_summary(m)  # an SfM map (issue 21): registered images, alignment
    print(json.dumps({**summary, **({"build_stats": build_stats} if build_stats else {}), **({"sfm": sfm} if sfm else {})}, indent=2))
    return 0


def cmd_map_verify(args) -> int:
    from ..map import verify_map
    from ..map.model import degenerate_problem

    m = verify_map(args.map)
    problem = degenerate_problem(m)  # whole and checksummed, but it cannot localize anything
    if problem:
        raise ValueError(f"{args.map}: degenerate map: {problem}")
    print(
        f"{args.map}: OK ({m.num_keyframes} keyframes, {m.num_points} points, {m.num_observations} observations; integrity: {m.integrity})"
    )
    return 0


def cmd_map_upgrade(args) -> int:
    from ..map import FORMAT_VERSION, Map

    m = Map.load(args.map, mmap=False)  # every file checked as written; an older manifest upgraded (map.upgrade_v1)
    was = m.integrity
    m.save(args.map)  # atomic: the old map stays until the new one is complete
    print(f"{args.map}: written as format version {FORMAT_VERSION} (was: {was})")
    return 0


def cmd_map_view(args) -> int:
    from ..options import refuse_unread
    from ..tools.view import write_map_view

    refuse_unread(args, "map view")
    shown = write_map_view(args.map, args.out, args.poses or (), args.truth, args.max_points, args.color_by)
    print(json.dumps(shown, indent=2))
    return 0


def cmd_map_index(args) -> int:
    from ..localize.match_index import build_match_words
    from ..map import Map

    if args.words < 1:
        raise ValueError(f"--words must be >= 1, got {args.words}")
    m = Map.load(args.map, mmap=False)
    words, points_word = build_match_words(m.points_descriptor, args.words)
    m.with_arrays(match_words=words, points_word=points_word).save(args.map)  # atomic, checked like every map array
    print(f"{args.map}: matching vocabulary of {len(words)} words over {m.num_points} points written")
    return 0


def cmd_map_refit_retrieval(args) -> int:
    from pathlib import Path

    from ..config import load_profile
    from ..localize.retrieval import refit_global_pca
    from ..map import Map

    profile = load_profile(args.profile)
    config = profile.retrieval
    if args.whitening is not None:
        if not 0.0 <= args.whitening <= 1.0:
            raise ValueError(f"--whitening {args.whitening}: give a power from 0 (plain PCA) to 1")
        config = profile.replace(retrieval={"whitening": args.whitening}).retrieval
    out = args.out or args.map
    map = Map.load(args.map, mmap=False)
    thumbnails = None
    if args.images is not None:
        from ..formats.inputs import inside_folder
        from ..localize.retrieval import keyframe_thumbnails

        images = Path(args.images)
        if not images.is_dir():
            raise FileNotFoundError(f"{images}: --images is not a folder")
        thumbnails = keyframe_thumbnails([inside_folder(images, name, "--images") for name in map.keyframe_names])
    refitted = refit_global_pca(map, config, thumbnails)
    refitted.save(out)  # atomic
    added = " and the keyframes' thumbnails added" if thumbnails is not None else ""
    fused = "thumbnail PCA refitted too" if refitted.has("keyframe_thumbnail") else "no thumbnails (--images adds them)"
    settings = f"whitening {config.whitening}, shrinkage {config.whitening_shrinkage}"
    print(f"{out}: keyframe descriptors' PCA refitted ({settings}){added}; {fused}")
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
    from ..build.builder import build_map_from_colmap
    from ..build.executors import executor_options
    from ..map import check_can_save
    from ..map.model import check_not_degenerate
    from ..options import map_build_mode, refuse_unread

    refuse_unread(args, "map build", map_build_mode(args))
    check_map_verb_outputs(args)  # --out and --work against every input, before any work (issue 28)
    if args.sfm:  # no poses: structure from motion (hierloc.build.sfm, extra [sfm])
        from ..build.sfm import cmd_build_sfm

        return cmd_build_sfm(args, _build_profile(args))
    check_can_save(args.out)  # refuse a non-map --out before the build, not after it
    if args.bag or args.trajectory:  # a recording (issue 20): keyframes chosen from the stream
        from ..build.recording import build_from_args

        built, stats = build_from_args(args, _build_profile(args))
    elif not args.colmap or not args.images:
        raise ValueError(
            "map build: give --colmap MODEL --images DIR (known poses), --bag BAG --image-topic T --poses ..., "
            "--images DIR --trajectory FILE, or --images DIR --sfm (no poses: structure from motion)"
        )
    else:
        built, stats = build_map_from_colmap(
            args.colmap,
            args.images,
            _build_profile(args),
            units=args.units or "metres",
            retrieval=not args.no_retrieval,
            work_dir=args.work,
            **executor_options(args),
        )
    check_not_degenerate(built, args.out)  # no build writes an empty or degenerate map (issue 28)
    built.save(args.out)
    _print_build_stats(stats, args.out)
    return 0


def _build_profile(args):
    """``--profile`` with ``--freak``: the paper's Direct+FREAK baseline needs FREAK per point, which
    drops the points FREAK cannot describe: an evaluation map's option, never a production map's.
    FREAK describes SIFT keypoints: with another profile's features (XFeat) it is refused, before any work."""
    from ..config import load_profile

    profile = load_profile(args.profile)
    if not getattr(args, "freak", False):
        return profile
    if profile.features.kind != "sift":
        raise ValueError(
            f"--freak does nothing with --profile {args.profile}: FREAK describes SIFT keypoints, its features are "
            f"{profile.features.kind}; refused"
        )
    return profile.replace(build={"freak": True})


def cmd_map_import_colmap(args) -> int:
    from ..build.executors import executor_options
    from ..build.import_colmap import import_colmap
    from ..map import check_can_save
    from ..map.model import check_not_degenerate
    from ..options import refuse_unread

    refuse_unread(args, "map import-colmap")
    check_can_save(args.out)  # refuse a non-map --out before the build, not after it
    check_map_verb_outputs(args)
    built, stats = import_colmap(
        args.sparse,
        args.database,
        args.images,
        _build_profile(args),
        units=args.units,
        retrieval=not args.no_retrieval,
        database_descriptors=args.database_descriptors,
        **executor_options(args),
    )
    check_not_degenerate(built, args.out)  # no build writes an empty or degenerate map (issue 28)
    built.save(args.out)
    _print_build_stats(stats, args.out)
    return 0


def cmd_map_import_kapture(args) -> int:
    from ..build.builder import build_map
    from ..build.executors import executor_options
    from ..config import load_profile
    from ..formats.kapture import read_kapture, resolve_kapture_dir
    from ..map import check_can_save
    from ..map.model import check_not_degenerate
    from ..options import refuse_unread

    refuse_unread(args, "map import-kapture")
    check_can_save(args.out)  # refuse a non-map --out before the build, not after it
    check_map_verb_outputs(args)
    folder = resolve_kapture_dir(args.kapture, "mapping")
    images = read_kapture(folder)
    built, stats = build_map(
        images, load_profile(args.profile), units="metres", retrieval=not args.no_retrieval, work_dir=args.work, **executor_options(args)
    )
    built.metadata["source"] = {"kapture": str(folder)}
    check_not_degenerate(built, args.out)  # no build writes an empty or degenerate map (issue 28)
    built.save(args.out)
    _print_build_stats(stats, args.out)
    return 0


def cmd_demo(args) -> int:
    from pathlib import Path

    from ..tools.demo import run_demo

    # --cache means what HIERLOC_CACHE means (the hierloc cache root): the demo lives in its demo/.
    cache_dir = Path(args.cache).expanduser() / "demo" if args.cache else None
    report = run_demo(cache_dir, args.profile, rebuild=bool(args.rebuild))
    return 0 if report["localization"]["localized"] > 0 else 1


def cmd_replay(args) -> int:
    from ..options import refuse_unread, replay_mode
    from ..stream.replay import replay

    refuse_unread(args, "replay", replay_mode(args))
    if args.bag:  # a recording (issue 20)
        from ..build.recording import replay_from_args

        return _print_replay_summary(replay_from_args(args))
    if not args.images:
        raise ValueError("give --images DIR (with --queries, --camera or --calibration), or --bag BAG --image-topic T")
    if (args.camera is not None or args.calibration is not None) and args.queries is not None:
        raise ValueError("give --queries (a camera per query) or --camera / --calibration (one for every image), not both")
    camera = args.camera
    if args.calibration is not None:
        from ..formats.intrinsics import camera_from_args

        camera = camera_from_args(args.camera, args.calibration)
    report = replay(
        args.map,
        args.images,
        args.out,
        queries=args.queries,
        camera=camera,
        gt=args.gt,
        prior=args.prior,
        profile=args.profile,
        report_path=args.report,
        resume=args.resume,
        budget_ms=args.budget,
        device=args.device,
        stream=args.stream,
    )
    return _print_replay_summary(report)


def _print_replay_summary(report: dict) -> int:
    keys = ("queries", "localized", "recall", "median_position_error_m", "budget_ms", "over_budget_fraction", "stream")
    summary = {k: report[k] for k in keys if k in report}
    summary["total_ms_p50"] = report["timing_ms"]["total"]["p50"]
    print(json.dumps(summary))
    return 0


def cmd_serve(args) -> int:
    from ..serve.service import serve

    return serve(args)
