"""``hierloc-bench localize`` and ``hierloc-bench scale``: localizer timings, per stage.

* ``localize``: a dataset folder (the layout of ``../shared/data``) or a map + query list;
  every query for each (N, ε, place loop) setting of the sweep; per-stage p50/p95, localized
  count and median errors. The map is built once (``--map`` reuses one).
* ``scale``: on a synthetic map of the paper's size (1,400 keyframes, 455k points): clustering
  at N prior keyframes (N consecutive keyframes, what retrieval returns near one place), the
  cost of loading the map with and without the integrity checks (``map.load_ms``), and matching
  (2,000 SIFT-like queries, 500 of them noisy copies of place points) against the hierarchy's
  places of set sizes (``--place-points``: the first P points of consecutive keyframes) and,
  with the same matcher, against whole maps of several sizes (``--direct-points``: direct
  matching), for every rule and ε, all interleaved within each frame; the summary gives the map
  size where direct matching crosses the frame budget and place/direct time ratios.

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
from .options import refuse_ignored

logger = get_logger("bench")


def add_parsers(verbs) -> None:
    p = verbs.add_parser("localize", help="per-stage p50/p95 of the localizer on a dataset, N / epsilon sweep")
    p.add_argument("dataset", help="dataset folder: map/ (COLMAP, known poses), images/, query list, queries_gt.txt")
    p.add_argument("--map", default=None, help="an existing hierloc map (default: build one from DATASET/map)")
    p.add_argument("--prior", default="oracle", choices=["retrieval", "oracle", "all"])
    p.add_argument("--num-prior", type=int, nargs="+", default=[10], help="N values (refused with --prior all: every keyframe)")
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

    p = verbs.add_parser("scale", help="clustering + matching (hierarchy's places vs direct) on a synthetic map of the paper's size")
    p.add_argument("--keyframes", type=int, default=1400)
    p.add_argument("--points", type=int, default=455_000)
    p.add_argument("--num-prior", type=int, nargs="+", default=[5, 10, 20], help="N of the clustering timings")
    p.add_argument("--place-points", type=int, nargs="+", default=[5000, 20_000, 40_000], help="the hierarchy's place sizes matched")
    p.add_argument(
        "--direct-points",
        type=int,
        nargs="*",
        default=[2_000, 5_000, 10_000, 50_000, 100_000, 455_000],
        help="map sizes of direct matching (all points); none: places only",
    )
    p.add_argument("--epsilon", type=float, nargs="+", default=[0.0, 0.5, 3.0, 9.0])
    p.add_argument("--rule", nargs="+", default=["ratio", "mutual"], choices=["ratio", "mutual"])
    p.add_argument("--profile", default="default", help="the matcher's settings (matching.*), rule and place size aside")
    p.add_argument(
        "--exact-points-per-check", type=int, default=None, help="override matching.exact_points_per_check (0: FLANN whenever epsilon > 0)"
    )
    p.add_argument("--flann-trees", type=int, default=None, help="override matching.flann_trees")
    p.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help="BLAS threads of the exact search (1: as the default profile's localizer runs it beside the network; 0: the library's)",
    )
    p.add_argument("--queries", type=int, default=2000, help="query descriptors per frame")
    p.add_argument("--frames", type=int, default=10, help="frames timed per place setting")
    p.add_argument("--direct-frames", type=int, default=3, help="frames timed per direct setting (455k points: seconds each)")
    p.add_argument("--budget-ms", type=float, default=100.0, help="the frame budget of the crossover")
    p.add_argument("--load-repeats", type=int, default=5, help="Map.load timings (0: skip)")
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
    from ..build.builder import build_map_from_colmap
    from ..config import load_profile
    from ..formats.queries import load_dataset_queries, load_queries_gt
    from ..geometry import pose_error
    from ..images import read_image
    from ..localize.localizer import Localizer
    from ..localize.priors import oracle_prior_frames
    from ..machine import machine_description
    from ..map import Map
    from ..metrics import timing_summary

    refuse_ignored(args, "localize")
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


def _place_of_size(built, start: int, size: int) -> np.ndarray:
    """The first ``size`` distinct points seen by keyframes start, start+1, ... (then start-1,
    start-2, ... at the end of the trajectory): a place as covisibility clustering of a long prior
    run returns it, ordered by first observer."""
    indptr, obs_point = built.arrays["keyframe_obs_indptr"], built.arrays["keyframe_obs_point"]
    seen = np.zeros(built.num_points, dtype=bool)
    parts, total = [], 0
    for keyframe in list(range(start, built.num_keyframes)) + list(range(start - 1, -1, -1)):
        points = np.asarray(obs_point[indptr[keyframe] : indptr[keyframe + 1]])
        points = points[~seen[points]]
        seen[points] = True
        parts.append(points)
        total += len(points)
        if total >= size:
            break
    return np.concatenate(parts)[:size].astype(np.int32)


def _crossover(sizes: list[int], times_ms: list[float], budget_ms: float) -> dict:
    """The measured map sizes bracketing ``budget_ms`` and the size interpolated linearly between them."""
    over = [i for i, t in enumerate(times_ms) if t > budget_ms]
    if not over:
        return {"first_over_points": None, "last_within_points": sizes[-1] if sizes else None, "interpolated_points": None}
    i = over[0]
    if i == 0:
        return {"first_over_points": sizes[0], "last_within_points": None, "interpolated_points": None}
    (s0, t0), (s1, t1) = (sizes[i - 1], times_ms[i - 1]), (sizes[i], times_ms[i])
    return {
        "first_over_points": s1,
        "last_within_points": s0,
        "interpolated_points": int(round(s0 + (budget_ms - t0) * (s1 - s0) / (t1 - t0))),
    }


def _scale_clustering(built, args, rng) -> list[dict]:
    """Clustering at the paper's N: what places today's priors give (their size is why the
    matching part of ``scale`` sets place sizes itself)."""
    from ..localize.clustering import Clusterer

    clusterer = Clusterer(built, max(args.num_prior))
    clusterer.warm_up()
    clustering = []
    for num in args.num_prior:
        starts = rng.integers(0, built.num_keyframes - num, args.frames)
        cluster_ms, sizes = [], []
        for s in starts:
            prior = np.arange(s, s + num, dtype=np.int32)
            t = time.perf_counter_ns()
            places = clusterer(prior)
            cluster_ms.append((time.perf_counter_ns() - t) / 1e6)
            sizes.append((len(places), places[0].num_points if places else 0))
        clustering.append(
            {
                "num_prior_frames": num,
                "clustering_ms": percentiles(cluster_ms),
                "places": percentiles([s[0] for s in sizes]),
                "largest_place_points": percentiles([s[1] for s in sizes]),
            }
        )
    return clustering


def _scale_matchers(built, profile, args, sets) -> dict:
    """One matcher per rule, buffers for the largest set, the overrides of the command line."""
    import dataclasses

    from ..localize.matching import Matcher

    largest = min(max(n for _, n in sets), built.num_points)
    matchers = {}
    for rule in args.rule:
        config = dataclasses.replace(profile.matching, rule=rule, max_place_points=largest)
        if args.exact_points_per_check is not None:
            config = dataclasses.replace(config, exact_points_per_check=args.exact_points_per_check)
        if args.flann_trees is not None:
            config = dataclasses.replace(config, flann_trees=args.flann_trees)
        matchers[rule] = Matcher(built, config, args.queries)
        matchers[rule].warm_up()
    return matchers


def _scale_matching(built, args, rng, sets, matchers):
    """Every (set, rule, epsilon) timed on the same queries, interleaved within each frame."""
    from ..tools.synthetic import random_sift_descriptors

    times = {(kind, n, rule, e): [] for kind, n in sets for rule in args.rule for e in args.epsilon}
    true_rate = {key: [] for key in times}
    agreement = {key: [] for key in times}
    methods = {key: set() for key in times}
    sizes_seen = {key: [] for key in times}
    for frame in range(max(args.frames, args.direct_frames)):  # --direct-frames above --frames: direct sets alone after
        for kind, wanted in sets:
            if frame >= (args.direct_frames if kind == "direct" else args.frames):
                continue
            size = min(wanted, built.num_points)
            # direct matching: the planted matches come from a place of the smallest size
            place = _place_of_size(built, int(rng.integers(0, built.num_keyframes)), size if kind == "place" else min(args.place_points))
            # Queries: noisy copies of 500 of the place's points + unrelated descriptors.
            true = rng.choice(place, min(500, len(place), args.queries), replace=False)
            noisy = built.points_descriptor[true].astype(np.int16) + rng.integers(-10, 11, (len(true), 128))
            query = np.concatenate([np.clip(noisy, 0, 255).astype(np.uint8), random_sift_descriptors(rng, args.queries - len(true))])
            if kind == "place":
                points = place[:size]
            else:
                others = rng.choice(built.num_points, min(size + len(place), built.num_points), replace=False)
                others = others[~np.isin(others, true)][: size - len(true)]
                points = np.concatenate([true, others]).astype(np.int32)
            for rule, matcher in matchers.items():
                exact = None
                for epsilon in sorted(args.epsilon):  # 0 first: the reference of the agreement
                    key = (kind, wanted, rule, epsilon)
                    t = time.perf_counter_ns()
                    q, p, _ = matcher(query, points, epsilon)
                    times[key].append((time.perf_counter_ns() - t) / 1e6)
                    methods[key].add(matcher.last_method)
                    sizes_seen[key].append(len(points))
                    planted = q < len(true)
                    true_rate[key].append(float(np.sum(p[planted] == true[q[planted]])) / len(true))
                    pairs = set(zip(q.tolist(), p.tolist()))
                    if epsilon == 0.0:
                        exact = pairs
                    elif exact is not None:
                        agreement[key].append(len(pairs & exact) / max(len(exact), 1))
    return times, true_rate, agreement, methods, sizes_seen


def cmd_scale(args) -> int:
    import os

    from ..config import load_profile
    from ..machine import machine_description
    from ..tools.synthetic import synthetic_map

    refuse_ignored(args, "scale")
    load_before = os.getloadavg()
    started = time.perf_counter()
    built = synthetic_map(args.keyframes, args.points, seed=0)
    build_s = time.perf_counter() - started
    load_ms = _load_cost(built, args.load_repeats) if args.load_repeats else None
    rng = np.random.default_rng(1)

    clustering = _scale_clustering(built, args, rng)

    # Matching: the hierarchy's place (--place-points) and direct matching against the whole map
    # (--direct-points, a map of that many points: the place's points plus random others), both
    # with the profile's matcher (one per rule, buffers for the largest set), every setting
    # interleaved within each frame so that a change of load hits them alike.
    profile = load_profile(args.profile)
    if args.blas_threads:
        from threadpoolctl import threadpool_limits

        threadpool_limits(args.blas_threads, user_api="blas")
    sets = [("place", n) for n in args.place_points] + [("direct", n) for n in args.direct_points]
    matchers = _scale_matchers(built, profile, args, sets)
    times, true_rate, agreement, methods, sizes_seen = _scale_matching(built, args, rng, sets, matchers)
    runs = []
    for key, values in times.items():
        if not values:
            continue
        kind, size, rule, epsilon = key
        runs.append(
            {
                "set": kind,
                "points": int(np.median(sizes_seen[key])),
                "rule": rule,
                "epsilon": epsilon,
                "frames": len(values),
                "matching_ms": percentiles(values),
                "method": sorted(methods[key]),
                # planted noisy copies returned with their own point, over all planted queries
                "true_match_rate": round(float(np.mean(true_rate[key])), 4),
                # share of the exact (epsilon 0) matches of the same rule and frame returned identically
                "exact_agreement": round(float(np.mean(agreement[key])), 4) if agreement[key] else None,
            }
        )
    summary = _scale_summary(runs, args)
    report = {
        "machine": machine_description() | {"load_average_before": [round(v, 2) for v in load_before]},
        "map": {
            "keyframes": built.num_keyframes,
            "points": built.num_points,
            "observations": built.num_observations,
            "build_s": round(build_s, 2),
            "load_ms": load_ms,
        },
        "profile": profile.name,
        "exact_points_per_check": matchers[args.rule[0]].exact_points_per_check,
        "flann_trees": matchers[args.rule[0]].config.flann_trees,
        "queries": args.queries,
        "blas_threads": args.blas_threads,
        "clustering": clustering,
        "runs": runs,
        "summary": summary,
    }
    report["machine"]["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    return _emit(report, args.out)


def _scale_summary(runs: list[dict], args) -> dict:
    """Per rule and epsilon: direct matching's crossover of the frame budget (--budget-ms) and the
    hierarchy's place matching over direct matching at the largest map (medians of p50s)."""
    out = {"budget_ms": args.budget_ms, "crossover": [], "place_over_direct": []}
    for rule in args.rule:
        for epsilon in sorted(args.epsilon):
            direct = sorted(
                (r["points"], r["matching_ms"]["p50"])
                for r in runs
                if r["set"] == "direct" and r["rule"] == rule and r["epsilon"] == epsilon
            )
            if direct:
                crossing = _crossover([d[0] for d in direct], [d[1] for d in direct], args.budget_ms)
                out["crossover"].append({"rule": rule, "epsilon": epsilon} | crossing)
            if not direct:
                continue
            largest, largest_ms = direct[-1]
            for r in runs:
                if r["set"] == "place" and r["rule"] == rule and r["epsilon"] == epsilon:
                    out["place_over_direct"].append(
                        {
                            "rule": rule,
                            "epsilon": epsilon,
                            "place_points": r["points"],
                            "direct_points": largest,
                            "ratio": round(r["matching_ms"]["p50"] / largest_ms, 4) if largest_ms else None,
                        }
                    )
    return out
