"""``hierloc-bench baselines``: the paper's comparison (Sarlin et al. 2018, Table 1) on one dataset.

``hierloc-bench baselines DIR [--map MAP] [--thresholds M ...] [--out report.json]``

Methods, each over every query that has ground truth:

* ``direct_freak``: FREAK of the query against all map points, PnP-RANSAC
  (:mod:`hierloc.bench.direct_freak`; the paper: 20.1 % recall);
* ``perfect_sift``: the hierarchical localizer with the oracle prior, the N keyframes nearest the
  ground-truth pose (the paper's "Perfect+SIFT", 39.3 %);
* ``hierarchical_all``: the hierarchical localizer with every keyframe as prior frames;
* ``hierarchical_retrieval``: with the retrieval prior (the paper's method), when the model and
  the map's keyframe descriptors are there; otherwise skipped, with the reason in the report.

DIR is a dataset of ``../shared/data``: the COLMAP layout (``map/``, ``images/``,
``queries_with_intrinsics.txt``, ``queries_gt.txt``) or a kapture one (``mapping/`` and
``query/``). Without ``--map`` the map is built from the known poses (``--save-map`` keeps it).

Recall at a threshold is the share of all GT queries localized within it (position error, as in
the paper); thresholds default to 5 / 10 / 25 cm, or to 2 / 5 / 10 mm for an object-scale scene
(map points within 0.5 m: templering is a ~10 cm object). Timing: p50 / p95 per profiler stage
over all queries of a method, failed ones included. One JSON document, the machine first.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..log import get_logger

logger = get_logger("bench")

METHODS = ("direct_freak", "perfect_sift", "hierarchical_all", "hierarchical_retrieval")
METRIC_THRESHOLDS_M = (0.05, 0.1, 0.25)
OBJECT_THRESHOLDS_M = (0.002, 0.005, 0.01)
OBJECT_SCALE_M = 0.5  # map points within this of their median: an object, not a room or a street


def add_parsers(verbs) -> None:
    p = verbs.add_parser("baselines", help="Direct+FREAK, Perfect+SIFT and the hierarchical localizer on a dataset")
    p.add_argument("dataset", help="dataset folder (COLMAP layout of ../shared/data, or kapture mapping/ + query/)")
    p.add_argument("--map", default=None, help="an existing hierloc map with points_freak (default: build one)")
    p.add_argument("--save-map", default=None, help="write the map built from the dataset here")
    p.add_argument("--profile", default="default")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=None,
        help="recall thresholds in metres (default: by scene scale, see the module doc)",
    )
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.set_defaults(func=cmd_baselines)


# --- the dataset ---------------------------------------------------------------------------------
def load_benchmark_dataset(root) -> tuple[list, list, dict]:
    """``(map_images, queries, gt)`` of a dataset folder.

    ``map_images``: ``[(name, path, Camera, world_from_camera)]`` for ``build.build_map``;
    ``queries``: ``[(name, image path, Camera)]``; ``gt``: ``{name: world_from_camera}``.
    """
    from ..formats.colmap import read_model
    from ..formats.queries import load_dataset_queries, load_queries_gt

    root = Path(root)
    if (root / "mapping" / "sensors").is_dir():
        from ..formats.kapture import read_kapture

        map_images = [tuple(image) for image in read_kapture(root / "mapping")]
        records = read_kapture(root / "query", require_poses=False) if (root / "query" / "sensors").is_dir() else []
        queries = [(r.name, r.path, r.camera) for r in records]
        gt = {r.name: r.world_from_camera for r in records}
        return map_images, queries, gt
    if not (root / "map").is_dir():
        raise ValueError(f"{root}: not a dataset folder (no map/ COLMAP model and no kapture mapping/)")
    model = read_model(root / "map")
    images_dir = root / "images"
    map_images = [
        (image.name, images_dir / image.name, model.cameras[image.camera_id], image.world_from_camera)
        for _, image in sorted(model.images.items())
    ]
    queries = [(name, images_dir / name, camera) for name, camera in load_dataset_queries(root)]
    gt = load_queries_gt(root / "queries_gt.txt") if (root / "queries_gt.txt").is_file() else {}
    return map_images, queries, gt


def default_thresholds(map) -> tuple[float, ...]:
    """Object-scale thresholds when the map's points lie within ``OBJECT_SCALE_M`` of their median."""
    points = np.asarray(map.points_xyz)
    if len(points) == 0:
        return METRIC_THRESHOLDS_M
    spread = np.percentile(np.linalg.norm(points - np.median(points, axis=0), axis=1), 95)
    return OBJECT_THRESHOLDS_M if spread < OBJECT_SCALE_M else METRIC_THRESHOLDS_M


# --- one method ----------------------------------------------------------------------------------
def evaluate_method(localize, queries, images: dict, gt: dict, thresholds) -> dict:
    """Run ``localize(name, image, camera) -> Result`` on every query; recall, errors, timings."""
    from ..geometry import pose_error
    from ..metrics import accuracy, build_report

    records = []
    for name, _, camera in queries:
        result = localize(name, images[name], camera)
        record = {"name": name, **result.to_dict()}
        if result.success:
            record["position_error_m"], record["rotation_error_deg"] = pose_error(result.world_from_camera, gt[name])
        else:
            record["position_error_m"] = record["rotation_error_deg"] = None
        records.append(record)
    report = build_report(records, with_ground_truth=True)
    errors = [r["position_error_m"] for r in records if r["success"]]
    report["recall"], report["precision"] = accuracy(errors, len(records), thresholds)
    report["total_ms_p50"] = report["timing_ms"]["total"]["p50"]
    report["failures"] = {r["name"]: r["reason"] for r in records if not r["success"]}
    return report


def _skip(reason: str) -> dict:
    return {"skipped": reason}


def run_method(method: str, map, profile, queries, images, gt, thresholds) -> dict:
    """One row of the table; ``{"skipped": why}`` when the method cannot run on this map."""
    from ..localizer import Localizer
    from ..priors import oracle_prior_frames

    if method == "direct_freak":
        from .direct_freak import DirectFreakLocalizer

        if not map.has("points_freak"):
            return _skip("the map has no points_freak (build it with FREAK)")
        localizer = DirectFreakLocalizer(map, profile)
        return evaluate_method(lambda name, image, camera: localizer.localize(image, camera), queries, images, gt, thresholds)
    if method == "perfect_sift":
        localizer = Localizer(map, profile.replace(localizer={"prior": "oracle"}), prior_source=None)
        num = int(profile.retrieval.num_prior_frames)

        def localize(name, image, camera):
            return localizer.localize(image, camera, prior_frames=oracle_prior_frames(map, gt[name], num))

        report = evaluate_method(localize, queries, images, gt, thresholds)
        report["num_prior_frames"] = num
        return report
    if method == "hierarchical_all":
        localizer = Localizer(map, profile.replace(localizer={"prior": "all"}))
        report = evaluate_method(lambda name, image, camera: localizer.localize(image, camera), queries, images, gt, thresholds)
        report["num_prior_frames"] = map.num_keyframes
        return report
    if method == "hierarchical_retrieval":
        try:
            localizer = Localizer(map, profile.replace(localizer={"prior": "retrieval"}))
        except ValueError as error:  # no model, or a map without keyframe descriptors
            return _skip(str(error))
        report = evaluate_method(lambda name, image, camera: localizer.localize(image, camera), queries, images, gt, thresholds)
        report["num_prior_frames"] = int(profile.retrieval.num_prior_frames)
        return report
    raise ValueError(f"unknown method {method!r}; use one of {METHODS}")


# --- the entry functions -------------------------------------------------------------------------
def baselines_report(dataset, map=None, profile="default", methods=METHODS, thresholds=None, save_map=None, progress: bool = True) -> dict:
    """The whole report as a dict (``cmd_baselines`` prints it). ``map``: a Map, a path or None."""
    from ..build import build_map
    from ..config import load_profile
    from ..features import read_image
    from ..map import Map
    from .machine import machine_description

    root = Path(dataset)
    if isinstance(profile, str):
        profile = load_profile(profile)
    map_images, queries, gt = load_benchmark_dataset(root)
    queries = [q for q in queries if q[0] in gt]
    if not queries:
        raise ValueError(f"{root}: no query with ground truth")
    started = time.perf_counter()
    map_source = str(map) if isinstance(map, (str, Path)) else ("given" if map is not None else "built")
    if map is None:
        map, _ = build_map(map_images, profile, progress=progress, retrieval=True)
        if save_map:
            map.save(save_map)
    elif not isinstance(map, Map):
        map = Map.load(map)
    build_s = time.perf_counter() - started
    thresholds = tuple(float(t) for t in thresholds) if thresholds else default_thresholds(map)
    images = {name: read_image(path) for name, path, _ in queries}
    results = {}
    for method in methods:
        t0 = time.perf_counter()
        results[method] = run_method(method, map, profile, queries, images, gt, thresholds)
        if progress:
            row = results[method]
            summary = (
                row if "skipped" in row else {"localized": row["localized"], "recall": row["recall"], "total_ms_p50": row["total_ms_p50"]}
            )
            logger.info(json.dumps({"method": method, **summary, "wall_s": round(time.perf_counter() - t0, 1)}))
    return {
        "machine": machine_description(),
        "dataset": str(root),
        "map": {"source": map_source, **map.summary(), "build_s": round(build_s, 2)},
        "profile": profile.name,
        "queries": len(queries),
        "thresholds_m": list(thresholds),
        "paper_recall": {"direct_freak": 0.201, "perfect_sift": 0.393},  # Sarlin et al. 2018, Table 1
        "methods": results,
    }


def cmd_baselines(args) -> int:
    report = baselines_report(args.dataset, args.map, args.profile, args.methods, args.thresholds, args.save_map)
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        from ..atomic import write_json_atomic

        write_json_atomic(Path(args.out), report)
    return 0
