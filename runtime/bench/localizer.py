"""``hierloc-bench localize`` and ``hierloc-bench scale``: localizer timings, per stage.

* ``localize``: a dataset folder (the layout of ``../shared/data``) or a map + query list;
  every query for each (N, ε, place loop) setting of the sweep; per-stage p50/p95, localized
  count and median errors. The map is built once (``--map`` reuses one).
* ``scale``: clustering and matching alone on a synthetic map of the paper's size (1,400
  keyframes, 455k points), and the cost of loading it with and without the integrity checks
  (``map.load_ms``): prior frames are N consecutive keyframes (what retrieval returns near
  one place), the queries 2,000 random SIFT-like descriptors, every ε of the sweep.

Both print one JSON document with the machine description first.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..log import get_logger
from ..profiler import percentiles
from ..threads import configure_threads

logger = get_logger("bench")


def add_parsers(verbs) -> None:
    p = verbs.add_parser("localize", help="per-stage p50/p95 of the localizer on a dataset, N / epsilon sweep")
    p.add_argument("dataset", help="dataset folder: map/ (COLMAP, known poses), images/, query list, queries_gt.txt")
    p.add_argument("--map", default=None, help="an existing hierloc map (default: build one from DATASET/map)")
    p.add_argument("--prior", default="oracle", choices=["retrieval", "oracle", "all"])
    p.add_argument("--num-prior", type=int, nargs="+", default=[10], help="N values (ignored by --prior all)")
    p.add_argument("--epsilon", type=float, nargs="+", default=[3.0])
    p.add_argument(
        "--loop",
        nargs="+",
        default=["pooled"],
        choices=["first", "best", "pooled"],
        help="first: stop at the first accepted place (paper); best: try every place; pooled: one PnP over all places' matches (hloc)",
    )
    p.add_argument("--profile", default="default")
    p.add_argument("--repeats", type=int, default=1, help="passes over the queries per setting")
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.set_defaults(func=cmd_localize)

    p = verbs.add_parser("scale", help="clustering + matching on a synthetic map of the paper's size")
    p.add_argument("--keyframes", type=int, default=1400)
    p.add_argument("--points", type=int, default=455_000)
    p.add_argument("--num-prior", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--epsilon", type=float, nargs="+", default=[0.0, 0.5, 3.0, 9.0])
    p.add_argument("--queries", type=int, default=2000, help="query descriptors per frame")
    p.add_argument("--frames", type=int, default=10, help="prior sets timed per setting")
    p.add_argument("--out", default=None)
    p.set_defaults(func=cmd_scale)


def _emit(report: dict, out: str | None) -> int:
    text = json.dumps(report, indent=1)
    print(text)  # the report is the output (stdout)
    if out:
        from ..atomic import write_json_atomic

        write_json_atomic(Path(out), report)
    return 0


def cmd_localize(args) -> int:
    from ..build import build_map_from_colmap
    from ..config import load_profile
    from ..formats.queries import load_dataset_queries, load_queries_gt
    from ..geometry import pose_error
    from ..images import read_image
    from ..localizer import Localizer
    from ..map import Map
    from ..metrics import timing_summary
    from ..priors import oracle_prior_frames
    from .machine import machine_description

    root = Path(args.dataset)
    profile = load_profile(args.profile).replace(localizer={"prior": args.prior})
    started = time.perf_counter()
    if args.map:
        built = Map.load(args.map)
    else:
        # Keyframe descriptors only when the retrieval prior needs them (they cost a network pass per keyframe).
        built, _ = build_map_from_colmap(root / "map", root / "images", profile, progress=False, retrieval=args.prior == "retrieval")
    build_s = time.perf_counter() - started
    queries = load_dataset_queries(root)
    gt = load_queries_gt(root / "queries_gt.txt") if (root / "queries_gt.txt").is_file() else None
    if args.prior == "oracle" and gt is None:
        raise ValueError(f"{root}: the oracle prior needs queries_gt.txt")
    images = {name: read_image(root / "images" / name) for name, _ in queries}
    runs = []
    num_priors = [built.num_keyframes] if args.prior == "all" else args.num_prior
    for loop in args.loop:
        for num in num_priors:
            for epsilon in args.epsilon:
                setting = profile.replace(
                    matching={"epsilon": epsilon},
                    retrieval={"num_prior_frames": num} if args.prior != "all" else {},
                    localizer={"place_loop": loop},
                )
                configure_threads(setting)
                localizer = Localizer(built, setting)
                timings, errors, localized, tried = [], [], 0, []
                for _ in range(args.repeats):
                    for name, camera in queries:
                        prior = oracle_prior_frames(built, gt[name], num) if args.prior == "oracle" else None
                        result = localizer.localize(images[name], camera, prior_frames=prior)
                        timings.append(result.timings)
                        tried.append(result.places_tried)
                        if result.success:
                            localized += 1
                            if gt is not None and name in gt:
                                errors.append(pose_error(result.world_from_camera, gt[name]))
                errors = np.array(errors).reshape(-1, 2)
                runs.append(
                    {
                        "loop": loop,
                        "num_prior_frames": num,
                        "epsilon": epsilon,
                        "frames": len(timings),
                        "localized": localized,
                        "median_position_error_m": float(np.median(errors[:, 0])) if len(errors) else None,
                        "median_rotation_error_deg": float(np.median(errors[:, 1])) if len(errors) else None,
                        "within_5mm": int((errors[:, 0] <= 0.005).sum()) if len(errors) else 0,
                        "within_5cm": int((errors[:, 0] <= 0.05).sum()) if len(errors) else 0,
                        "mean_places_tried": float(np.mean(tried)) if tried else 0.0,
                        "timing_ms": timing_summary(timings),
                    }
                )
                logger.info(
                    json.dumps(
                        {k: runs[-1][k] for k in ("loop", "num_prior_frames", "epsilon", "localized")}
                        | {"total_p50": runs[-1]["timing_ms"]["total"]["p50"]}
                    )
                )
    report = {
        "machine": machine_description(),
        "dataset": str(root),
        "map": built.summary(),
        "map_build_s": round(build_s, 2),
        "prior": args.prior,
        "queries": len(queries),
        "runs": runs,
    }
    return _emit(report, args.out)


def _load_cost(built, repeats: int = 5) -> dict:
    """Map.load with and without its integrity checks (sha256 of every file, CSR cross-check),
    interleaved, medians; the map saved to a temp dir (files in the page cache, as on a robot
    that just wrote or read its map)."""
    import tempfile

    from ..atomic import sha256_file
    from ..map import Map

    with tempfile.TemporaryDirectory(prefix="hierloc-scale-") as folder:
        path = Path(folder) / "map"
        built.save(path)
        files = sorted(path.glob("*.npy"))
        times: dict[str, list[float]] = {"unchecked": [], "checked": [], "sha256_only": []}
        for _ in range(repeats):
            for name, step in (
                ("unchecked", lambda: Map.load(path, verify=False)),
                ("checked", lambda: Map.load(path)),
                ("sha256_only", lambda: [sha256_file(f) for f in files]),
            ):
                t = time.perf_counter()
                step()
                times[name].append((time.perf_counter() - t) * 1e3)
        total = sum(f.stat().st_size for f in files)
    return {name: round(float(np.median(v)), 1) for name, v in times.items()} | {"map_mb": round(total / 1e6, 1)}


def cmd_scale(args) -> int:
    from ..clustering import Clusterer
    from ..config import load_profile
    from ..matching import Matcher
    from ..synthetic import random_sift_descriptors, synthetic_map
    from .machine import machine_description

    started = time.perf_counter()
    built = synthetic_map(args.keyframes, args.points, seed=0)
    build_s = time.perf_counter() - started
    load_ms = _load_cost(built)
    profile = load_profile("default")
    rng = np.random.default_rng(1)
    clusterer = Clusterer(built, max(args.num_prior))
    clusterer.warm_up()
    matcher = Matcher(built, profile.matching, args.queries)
    matcher.warm_up()
    runs = []
    for num in args.num_prior:
        starts = rng.integers(0, built.num_keyframes - num, args.frames)
        priors = [np.arange(s, s + num, dtype=np.int32) for s in starts]
        cluster_ms, sizes = [], []
        for prior in priors:
            t = time.perf_counter_ns()
            places = clusterer(prior)
            cluster_ms.append((time.perf_counter_ns() - t) / 1e6)
            sizes.append((len(places), places[0].num_points if places else 0))
        largest = [clusterer(prior)[0].point_indices.copy() for prior in priors[:3]]
        for epsilon in args.epsilon:
            match_ms, counts, methods = [], [], set()
            for points in largest:
                # Queries: noisy copies of 500 of the place's points + unrelated descriptors.
                true = rng.choice(points, min(500, len(points)), replace=False)
                noisy = np.clip(built.points_descriptor[true].astype(np.int16) + rng.integers(-10, 11, (len(true), 128)), 0, 255).astype(
                    np.uint8
                )
                query = np.concatenate([noisy, random_sift_descriptors(rng, args.queries - len(true))])
                matcher(query, points, epsilon)
                t = time.perf_counter_ns()
                q, p, _ = matcher(query, points, epsilon)
                match_ms.append((time.perf_counter_ns() - t) / 1e6)
                methods.add(matcher.last_method)
                counts.append(float(np.mean(p[q < len(true)] == true[q[q < len(true)]])) if len(q) else 0.0)
            runs.append(
                {
                    "num_prior_frames": num,
                    "epsilon": epsilon,
                    "clustering_ms": percentiles(cluster_ms),
                    "places": percentiles([s[0] for s in sizes]),
                    "largest_place_points": percentiles([s[1] for s in sizes]),
                    "matching_ms": percentiles(match_ms),
                    "matching_method": sorted(methods),
                    "true_match_rate": round(float(np.mean(counts)), 4),
                }
            )
            logger.info(
                json.dumps({k: runs[-1][k] for k in ("num_prior_frames", "epsilon")} | {"match_p50": runs[-1]["matching_ms"]["p50"]})
            )
    report = {
        "machine": machine_description(),
        "map": {
            "keyframes": built.num_keyframes,
            "points": built.num_points,
            "observations": built.num_observations,
            "build_s": round(build_s, 2),
            "load_ms": load_ms,
        },
        "queries": args.queries,
        "runs": runs,
    }
    return _emit(report, args.out)
