"""``hierloc-bench sfm DATASET...``: the SfM map (:mod:`hierloc.build.sfm`) beside pycolmap's own pipeline
(``extract_features`` + ``match_exhaustive`` + ``incremental_mapping``) on the same images in the
same run, and beside the known-pose map on the same queries (issue 21's table).

Per dataset: registered / total map images, points, the alignment residual (median, to the
dataset's known poses), recall at the dataset's thresholds of the aligned SfM map and of the
known-pose map (``hierloc replay``, retrieval prior), and the build times per stage of both
pipelines. A dataset without ``map/`` (sacre_coeur) is reconstructed with unknown intrinsics
(one camera per image) and reports registration only.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from ..log import get_logger

logger = get_logger("bench.sfm")


def _dataset_images(dataset: Path):
    """(images folder, map image names, known camera or None, known model folder or None)."""
    from ..formats.colmap import read_model

    if (dataset / "map").is_dir():
        model = read_model(dataset / "map")
        names = sorted(image.name for image in model.images.values())
        cameras = set(model.cameras.values())
        return dataset / "images", names, (next(iter(cameras)) if len(cameras) == 1 else None), dataset / "map"
    folder = dataset / "mapping" if (dataset / "mapping").is_dir() else dataset / "images"
    from ..build.sfm import list_images

    return folder, list_images(folder), None, None


def _pycolmap_pipeline(images: Path, names: list, camera, work: Path) -> dict:
    """pycolmap's own SfM on the same images: SIFT extraction, exhaustive matching (with its
    verification), incremental mapping with the same mapper settings as :mod:`hierloc.build.sfm`."""
    import pycolmap

    from ..build.sfm import MIN_IMAGES

    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    if camera is not None:
        reader.camera_model = camera.model
        reader.camera_params = ",".join(repr(float(p)) for p in camera.params)
    mode = pycolmap.CameraMode.SINGLE if camera is not None else pycolmap.CameraMode.PER_IMAGE
    stages = {}
    t0 = time.perf_counter()
    pycolmap.extract_features(database, images, image_names=names, camera_mode=mode, reader_options=reader, device=pycolmap.Device.cpu)
    stages["features_s"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
    stages["matching_and_verification_s"] = round(time.perf_counter() - t0, 2)
    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.min_model_size = MIN_IMAGES
    mapper.random_seed = 0
    if camera is not None:
        mapper.ba_refine_focal_length = mapper.ba_refine_principal_point = mapper.ba_refine_extra_params = False
        mapper.mapper.abs_pose_refine_focal_length = mapper.mapper.abs_pose_refine_extra_params = False
    t0 = time.perf_counter()
    (work / "sparse").mkdir()
    models = sorted(pycolmap.incremental_mapping(database, images, work / "sparse", mapper).values(), key=lambda r: -r.num_reg_images())
    stages["mapping_s"] = round(time.perf_counter() - t0, 2)
    best = models[0] if models else None
    return {
        "registered": int(best.num_reg_images()) if best else 0,
        "models": len(models),
        "points": int(best.num_points3D()) if best else 0,
        "mean_reprojection_error_px": float(best.compute_mean_reprojection_error()) if best else None,
        "stage_s": stages,
        "total_s": round(sum(stages.values()), 2),
    }


def _recall(map_path: Path, dataset: Path, out: Path, thresholds, profile) -> dict:
    from ..stream.replay import replay

    queries, gt = dataset / "queries_with_intrinsics.txt", dataset / "queries_gt.txt"
    report = replay(map_path, dataset / "images", out, queries=queries, gt=gt, profile=profile, progress=False)
    errors = []
    for line in out.read_text().splitlines():
        record = json.loads(line)
        errors.append(record.get("position_error_m") if record.get("success") else None)
    errors = np.array([np.inf if e is None else e for e in errors])
    return {
        "localized": int(report["localized"]),
        "queries": int(report["queries"]),
        "recall": {f"{t:g}m": float((errors <= t).mean()) for t in thresholds},
        "median_position_error_m": float(np.median(errors)) if len(errors) else None,
    }


def benchmark_dataset(dataset: Path, out: Path, profile_name: str = "default", max_images: int | None = None) -> dict:
    from ..build.builder import build_map_from_colmap
    from ..build.sfm import SfmOptions, build_sfm_maps
    from ..config import load_profile
    from ..eval.evaluate import default_thresholds
    from ..machine import machine_description

    dataset = Path(dataset)
    out = Path(out) / dataset.name
    out.mkdir(parents=True, exist_ok=True)
    images, names, camera, model_dir = _dataset_images(dataset)
    if max_images is not None and len(names) > max_images:
        keep = np.unique(np.round(np.linspace(0, len(names) - 1, max_images)).astype(int))
        names = [names[i] for i in keep]
    image_list = out / "images.txt"
    image_list.write_text("".join(f"{n}\n" for n in names))
    profile = load_profile(profile_name)
    load_start = os.getloadavg()[0]
    options = SfmOptions(
        camera=camera,
        camera_per_image=camera is None,
        image_list=str(image_list),
        align=str(model_dir) if model_dir else None,
        work_dir=str(out / "hierloc.build.sfm"),
        progress=False,
    )
    t0 = time.perf_counter()
    (model,) = build_sfm_maps(images, profile, options)
    hierloc_total = time.perf_counter() - t0
    sfm_map = out / "sfm_map"
    model.map.save(sfm_map)
    report = model.report
    ours = {
        "registered": report["registered"],
        "images": report["images"],
        "models": report["models"],
        "sfm_points": report["sfm_points"],
        "map_points": model.map.num_points,
        "mean_reprojection_error_px": report["sfm_mean_reprojection_error_px"],
        "pairs": report["pairs"],
        "stage_s": report["stage_s"],
        "total_s": round(hierloc_total, 2),
        "unregistered": report["unregistered"],
        "other_models": [len(m["images"]) for m in report["other_models"]],
    }
    if "alignment" in report:
        ours["alignment_residual_median"] = report["alignment"]["residual_median"]
        ours["alignment_inliers"] = f"{report['alignment']['inliers']}/{report['alignment']['matched']}"
    pycolmap_report = _pycolmap_pipeline(images, names, camera, out / "pycolmap")
    result = {
        "dataset": dataset.name,
        "profile": profile_name,
        "hierloc_sfm": ours,
        "pycolmap_pipeline": pycolmap_report,
        "build_time_ratio": round(hierloc_total / pycolmap_report["total_s"], 3) if pycolmap_report["total_s"] else None,
    }
    if model_dir is not None and (dataset / "queries_gt.txt").is_file():
        known, _ = build_map_from_colmap(model_dir, images, profile, progress=False)
        known_path = out / "known_map"
        known.save(known_path)
        thresholds = default_thresholds(known)
        result["thresholds_m"] = list(thresholds)
        result["recall_sfm_map"] = _recall(sfm_map, dataset, out / "sfm_poses.jsonl", thresholds, profile)
        result["recall_known_map"] = _recall(known_path, dataset, out / "known_poses.jsonl", thresholds, profile)
    result["load_1min"] = [round(load_start, 2), round(os.getloadavg()[0], 2)]
    result["machine"] = machine_description()
    return result


def cmd_sfm(args) -> int:
    reports = []
    for dataset in args.datasets:
        report = benchmark_dataset(Path(dataset), Path(args.out), args.profile, args.max_images)
        logger.info("%s: %s", report["dataset"], json.dumps({k: v for k, v in report.items() if k != "machine"}))
        reports.append(report)
    text = json.dumps(reports, indent=2)
    print(text)
    (Path(args.out) / "sfm_report.json").write_text(text + "\n")
    return 0


def add_parsers(verbs) -> None:
    p = verbs.add_parser("sfm", help="SfM maps (map build --sfm) vs pycolmap's own pipeline and the known-pose maps")
    p.add_argument("datasets", nargs="+", help="dataset folders (../shared/data layout)")
    p.add_argument("--out", required=True, help="folder for the maps, work folders and sfm_report.json")
    p.add_argument("--profile", default="default")
    p.add_argument("--max-images", type=int, default=None, help="at most this many map images per dataset, evenly spaced")
    p.set_defaults(func=cmd_sfm)
