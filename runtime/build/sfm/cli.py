"""``map build --sfm``'s arguments and command (:func:`cmd_build_sfm`), the build report, and
``map info``'s lines for an SfM map."""

from __future__ import annotations

import shutil
from pathlib import Path

from .options import SfmError, SfmOptions, import_pycolmap
from .work import claim_work_dir, default_work_dir


# --- the command line ----------------------------------------------------------------------------
def add_arguments(p) -> None:
    """``hierloc map build``'s SfM options (the verb's hook in :mod:`hierloc.cli.main`)."""
    g = p.add_argument_group("structure from motion (--sfm: no poses; extra [sfm], pycolmap)")
    g.add_argument("--sfm", action="store_true", help="reconstruct the poses from --images alone (pycolmap's incremental mapper)")
    g.add_argument(
        "--sfm-every", type=float, default=0.5, metavar="S", help="--bag ... --sfm: one image every S seconds of the topic (default 0.5)"
    )
    g.add_argument("--single-camera", action="store_true", help="unknown intrinsics shared by every image, refined (the default)")
    g.add_argument("--camera-per-image", action="store_true", help="unknown intrinsics, one camera per image (mixed cameras)")
    g.add_argument("--sequential", type=int, default=0, metavar="K", help="also match each image with the K next in name order")
    g.add_argument(
        "--retrieval-pairs",
        type=int,
        default=20,
        metavar="K",
        help="above --exhaustive-max: pairs with each image's K nearest by global descriptor",
    )
    g.add_argument(
        "--exhaustive-max",
        type=int,
        default=41,
        metavar="N",
        help="match every pair up to N images (default 41: fewer pairs than 20 retrieval pairs each)",
    )
    g.add_argument(
        "--min-pair-matches",
        type=int,
        default=30,
        metavar="M",
        help="pairs with fewer matches are not verified, nor pairs with fewer inliers mapped (default 30)",
    )
    g.add_argument("--max-images", type=int, default=None, metavar="N", help="at most N images, evenly spaced in name order")
    g.add_argument("--resume", action="store_true", help="continue from the kept database (WORK: OUT.sfm, or --work)")
    g.add_argument("--align", default=None, help="known positions: a TUM trajectory, a COLMAP model folder, or a csv of 'name x y z'")
    g.add_argument(
        "--align-max-error",
        type=float,
        default=None,
        help="alignment inlier threshold in the positions' units (default: 5%% of their spread)",
    )
    g.add_argument("--all-models", action="store_true", help="write every model the mapper makes (OUT, OUT-1, ...), not only the largest")


def _check_arguments(args) -> None:
    numbers = {
        "--sequential": (args.sequential, 0),
        "--retrieval-pairs": (args.retrieval_pairs, 1),
        "--exhaustive-max": (args.exhaustive_max, 2),
        "--min-pair-matches": (args.min_pair_matches, 0),
    }
    for flag, (value, least) in numbers.items():
        if value < least:
            raise SfmError(f"{flag} {value}: must be >= {least}")
    if args.colmap:
        raise SfmError("--sfm reconstructs the poses: give --images, not --colmap")
    if args.single_camera and (args.camera or args.calibration or args.camera_per_image):
        raise SfmError("--single-camera (unknown, shared intrinsics) excludes --camera, --calibration and --camera-per-image")
    if args.camera and args.calibration:
        raise SfmError("give the known intrinsics once: --camera or --calibration")
    if not args.sfm_every > 0:
        raise SfmError(f"--sfm-every {args.sfm_every}: must be > 0 seconds")
    if args.align_max_error is not None and not args.align_max_error > 0:
        raise SfmError(f"--align-max-error {args.align_max_error}: must be > 0")


def model_out_path(out, index: int) -> Path:
    """Where model ``index`` of ``--all-models`` goes: OUT for the largest, then OUT-1, OUT-2, ..."""
    out = Path(out)
    return out if index == 0 else out.parent / f"{out.name}-{index}"


def cmd_build_sfm(args, profile) -> int:
    """``hierloc map build --sfm``; ``profile``: the build's (``--profile`` with ``--freak``)."""
    from ...formats.intrinsics import camera_from_args
    from ...map import check_can_save
    from ...map.model import check_not_degenerate

    _check_arguments(args)
    import_pycolmap()  # before any work: the message names the extra
    camera = camera_from_args(args.camera, args.calibration) if (args.camera or args.calibration) else None
    check_can_save(args.out)
    images, bag_source = args.images, None
    if args.bag:  # a bag without poses (issue 21 item 5): its images, one every --sfm-every seconds
        from ..recording import write_bag_images

        if not args.image_topic or args.images or args.poses:
            raise SfmError("--bag ... --sfm: give --image-topic, and neither --images nor --poses (the poses are what SfM finds)")
        claim_work_dir(Path(args.work or default_work_dir(args.out)))  # before a bag image is written there
        images = Path(args.work or default_work_dir(args.out)) / "images"
        if images.is_dir() and not args.resume:  # an earlier bag's images would join this one's
            shutil.rmtree(images)
        _, camera, bag_source = write_bag_images(
            args.bag, args.image_topic, images, args.sfm_every, args.camera_info_topic, camera, profile.features.max_image_pixels
        )
    elif not args.images:
        raise SfmError("--sfm: give --images DIR (or --bag BAG --image-topic T)")
    options = SfmOptions(
        camera=camera,
        camera_per_image=args.camera_per_image,
        sequential=args.sequential,
        retrieval_pairs=args.retrieval_pairs,
        exhaustive_max=args.exhaustive_max,
        min_pair_matches=args.min_pair_matches,
        max_images=args.max_images,
        image_list=args.image_list,
        resume=args.resume,
        align=args.align,
        align_max_error=args.align_max_error,
        all_models=args.all_models,
        work_dir=args.work,
        units=args.units,
        retrieval=not args.no_retrieval,
    )
    from . import build_sfm_maps  # looked up on the package at call time, where tests replace it

    models = build_sfm_maps(images, profile, options, out=args.out)
    for index, model in enumerate(models):
        path = model_out_path(args.out, index)
        check_can_save(path)
        check_not_degenerate(model.map, path)  # no build writes an empty or degenerate map (issue 28)
        if bag_source is not None:
            model.map.metadata["source"] = bag_source
        model.map.save(path)
        print_report(model.report, path)
    return 0


def print_report(report: dict, path) -> None:
    """The build's summary on stdout (also in the manifest's ``metadata.sfm``)."""
    print(f"map written to {path}")
    print(f"  registered: {report['registered']}/{report['images']} images (model {report['model'] + 1} of {report['models']})")
    if report["unregistered"]:
        print(f"  unregistered: {', '.join(report['unregistered'])}")
    if report["unreadable"]:
        print(f"  unreadable (skipped): {', '.join(u['name'] for u in report['unreadable'])}")
    print(f"  points: {report['sfm_points']}, mean track length {report['sfm_mean_track_length']:.2f}")
    print(f"  mean reprojection error: {report['sfm_mean_reprojection_error_px']:.3f} px")
    for other in report["other_models"]:
        print(f"  model {other['model'] + 1} (not this map): {len(other['images'])} images: {', '.join(other['images'][:20])}")
    alignment = report.get("alignment")
    if alignment:
        print(
            f"  aligned to {alignment['source']}: {alignment['inliers']}/{alignment['matched']} inliers, scale {alignment['scale']:.6g}, "
            f"residual median {alignment['residual_median']:.4g} (max {alignment['residual_max']:.4g})"
        )
    else:
        print("  units: arbitrary (no --align): distances in this map are unscaled")
    print("  time: " + ", ".join(f"{k} {v:.1f}" for k, v in report["stage_s"].items()) + f", total {report['build_time_s']:.1f} s")


def info_summary(m) -> dict | None:
    """The SfM record ``hierloc map info`` prints (``metadata.sfm``, less the stage times), or None."""
    sfm = m.metadata.get("sfm")
    if not isinstance(sfm, dict):
        return None
    keys = ("registered", "images", "unregistered", "models", "sfm_points", "sfm_mean_track_length", "sfm_mean_reprojection_error_px")
    summary = {k: sfm[k] for k in keys if k in sfm}
    summary["unreadable"] = [u.get("name") for u in sfm.get("unreadable") or []]
    summary["other_models"] = [len(o.get("images") or []) for o in sfm.get("other_models") or []]
    alignment = sfm.get("alignment")
    if alignment:
        summary["alignment"] = {k: alignment.get(k) for k in ("source", "matched", "inliers", "scale", "residual_median", "residual_max")}
    return summary


def info_lines(m) -> list[str]:
    """What ``hierloc map info`` adds for an SfM map (warnings on stderr)."""
    lines = []
    if m.units == "arbitrary":
        lines.append("units are arbitrary (an SfM map built without --align): distances are unscaled")
    sfm = m.metadata.get("sfm") or {}
    if sfm.get("unregistered"):
        lines.append(f"{len(sfm['unregistered'])} image(s) did not register (no map there): {', '.join(sfm['unregistered'])}")
    return lines
