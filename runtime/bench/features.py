"""``hierloc-bench features``: SIFT vs XFeat local features, same frames, one run.

``hierloc-bench features DATASET... [--maps DIR] [--repeats R]``: per dataset, a map per kind
(built with the ``default`` (RootSIFT) and ``xfeat`` profiles, or reused from ``--maps DIR/NAME_KIND``),
its build time and size on disk; then every query through four localizers, SIFT and XFeat, each
with the oracle and the retrieval prior, *interleaved frame by frame* (the order rotates per
frame) so that load on the shared machine hits all alike. Reported per kind and prior: recall at
the dataset's thresholds (:func:`hierloc.bench.baselines.default_thresholds`), median position
and rotation errors, p50 of every profiler stage; the precision of the correspondences themselves
(``median_inlier_gt_reprojection_px``: the pose's inliers reprojected with the *ground-truth* pose,
median per frame, then over frames: map-point and keypoint error together, free of the solver); and
the per-frame ratio XFeat / SIFT of the ``features`` stage and of the total (median over frames;
both measured on the same frame).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..log import get_logger
from ..threads import configure_threads

logger = get_logger("bench")
KINDS = {"sift": "default", "xfeat": "xfeat"}
PRIORS = ("oracle", "retrieval")


def add_parsers(verbs) -> None:
    p = verbs.add_parser("features", help="SIFT vs XFeat: build, recall and per-stage time on the same frames")
    p.add_argument("datasets", nargs="+", help="dataset folders (the layout of ../shared/data)")
    p.add_argument("--maps", default=None, help="keep / reuse the maps here as NAME_sift, NAME_xfeat")
    p.add_argument("--repeats", type=int, default=1, help="passes over the queries (timings only from all)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.set_defaults(func=cmd_features)


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).iterdir() if f.is_file())


def _map_for(kind: str, name: str, map_images, maps_dir: Path | None):
    from ..build.builder import build_map
    from ..config import load_profile
    from ..map import Map

    target = maps_dir / f"{name}_{kind}" if maps_dir else None
    if target is not None and (target / "manifest.json").is_file():
        built = Map.load(target)
        stats = (built.metadata.get("build") or {}).get("stats") or {}
        return built, {
            "build_s": stats.get("build_time_s"),
            "features_s": stats.get("features_s"),
            "reused": True,
            "bytes": _dir_bytes(target),
        }
    started = time.perf_counter()
    built, stats = build_map(map_images, load_profile(KINDS[kind]), progress=False, retrieval=True)
    build_s = time.perf_counter() - started
    info = {"build_s": round(build_s, 2), "features_s": stats.get("features_s"), "reused": False}
    if target is not None:
        built.save(target)
        info["bytes"] = _dir_bytes(target)
    return built, info


def inlier_gt_reprojection_px(result, world_from_camera) -> float | None:
    """Median reprojection error (working pixels) of the result's inliers under the true pose."""
    import cv2

    from ..geometry import invert_pose

    if not result.success or result.inlier_points_3d is None or not len(result.inlier_points_3d):
        return None
    camera_from_world = invert_pose(world_from_camera)
    rvec, _ = cv2.Rodrigues(camera_from_world[:3, :3])
    camera = result.working_camera
    projected, _ = cv2.projectPoints(
        np.asarray(result.inlier_points_3d, np.float64), rvec, camera_from_world[:3, 3], camera.K, camera.distortion
    )
    return float(np.median(np.linalg.norm(projected.reshape(-1, 2) - result.inlier_points_2d, axis=1)))


def features_report(dataset, maps_dir=None, repeats: int = 1) -> dict:
    from ..config import load_profile
    from ..eval.evaluate import default_thresholds
    from ..formats.dataset import load_dataset
    from ..geometry import pose_error
    from ..images import read_image
    from ..localize.localizer import Localizer
    from ..localize.priors import oracle_prior_frames
    from ..metrics import accuracy

    root = Path(dataset)
    maps_dir = Path(maps_dir) if maps_dir else None
    if maps_dir:
        maps_dir.mkdir(parents=True, exist_ok=True)
    map_images, queries, gt = load_dataset(root)
    queries = [q for q in queries if q[0] in gt]
    if not queries:
        raise ValueError(f"{root}: no query with ground truth")
    maps, map_info = {}, {}
    for kind in KINDS:
        maps[kind], map_info[kind] = _map_for(kind, root.name, map_images, maps_dir)
        map_info[kind].update(
            points=maps[kind].num_points, observations=maps[kind].num_observations, descriptor=maps[kind].local_descriptor
        )
        logger.info("%s %s map: %s", root.name, kind, {k: v for k, v in map_info[kind].items() if k != "descriptor"})
    thresholds = default_thresholds(maps["sift"])
    images = {name: read_image(path) for name, path, _ in queries}
    localizers = {}
    configure_threads(load_profile(KINDS["sift"]))
    for kind, profile_name in KINDS.items():
        profile = load_profile(profile_name)
        num = int(profile.retrieval.num_prior_frames)
        localizers[(kind, "oracle")] = (Localizer(maps[kind], profile.replace(localizer={"prior": "oracle"})), num)
        localizers[(kind, "retrieval")] = (Localizer(maps[kind], profile.replace(localizer={"prior": "retrieval"})), num)
    keys = list(localizers)
    records = {key: [] for key in keys}
    for rep in range(repeats):
        for index, (name, _, camera) in enumerate(queries):
            shift = (index + rep) % len(keys)
            for key in keys[shift:] + keys[:shift]:
                localizer, num = localizers[key]
                prior = oracle_prior_frames(maps[key[0]], gt[name], num) if key[1] == "oracle" else None
                result = localizer.localize(images[name], camera, prior_frames=prior)
                error = pose_error(result.world_from_camera, gt[name]) if result.success else (None, None)
                records[key].append(
                    {
                        "name": name,
                        "rep": rep,
                        "success": result.success,
                        "position_error_m": error[0],
                        "rotation_error_deg": error[1],
                        "timings": result.timings,
                        "keypoints": result.num_keypoints,
                        "inliers": result.num_inliers,
                        "gt_reprojection_px": inlier_gt_reprojection_px(result, gt[name]) if rep == 0 else None,
                    }
                )
    methods = {}
    for key, rows in records.items():
        first = [r for r in rows if r["rep"] == 0]
        errors = [r["position_error_m"] for r in first if r["success"]]
        recall, _ = accuracy(errors, len(first), thresholds)
        stages = sorted({s for r in rows for s in r["timings"]})
        methods[f"{key[0]}/{key[1]}"] = {
            "localized": int(sum(r["success"] for r in first)),
            "recall": recall,
            "median_position_error_m": float(np.median(errors)) if errors else None,
            "median_rotation_error_deg": float(np.median([r["rotation_error_deg"] for r in first if r["success"]])) if errors else None,
            "median_keypoints": float(np.median([r["keypoints"] for r in rows])),
            "median_inliers": float(np.median([r["inliers"] for r in first if r["success"]])) if errors else None,
            "median_inlier_gt_reprojection_px": (
                round(float(np.median([r["gt_reprojection_px"] for r in first if r["gt_reprojection_px"] is not None])), 3)
                if errors
                else None
            ),
            "p50_ms": {s: round(float(np.median([r["timings"].get(s, 0.0) for r in rows])), 2) for s in stages},
        }
    ratios = {}
    for prior in PRIORS:
        sift, xfeat = records[("sift", prior)], records[("xfeat", prior)]
        for stage in ("features", "total"):
            per_frame = [x["timings"][stage] / s["timings"][stage] for s, x in zip(sift, xfeat) if s["timings"][stage] > 0]
            ratios[f"{prior}/{stage}"] = round(float(np.median(per_frame)), 3)
    return {
        "dataset": str(root),
        "queries": len(queries),
        "repeats": repeats,
        "thresholds_m": list(thresholds),
        "maps": map_info,
        "methods": methods,
        "xfeat_over_sift_median_per_frame": ratios,
    }


def cmd_features(args) -> int:
    from ..machine import machine_description

    report = {"machine": machine_description(), "datasets": {}}
    for dataset in args.datasets:
        report["datasets"][Path(dataset).name] = features_report(dataset, args.maps, args.repeats)
        logger.info(json.dumps({Path(dataset).name: report["datasets"][Path(dataset).name]["xfeat_over_sift_median_per_frame"]}))
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0
