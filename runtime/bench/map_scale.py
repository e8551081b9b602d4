"""``hierloc-bench map-scale DATASET``: a building's size (issue 29, item 5) on this machine.

The dataset's map (known poses) is padded with synthetic keyframes far from it (a corridor 10 km away:
``PADDING_POINTS`` new points per keyframe, each seen by two keyframes, random descriptors) up to each
``--keyframes`` count; each padded map is saved and then, in a fresh process, loaded (every sha256
checked), made into a localizer and used to localize the dataset's queries with the retrieval prior:
load time, resident memory (after the load, after the localizer, the peak: ``VmHWM``, this process's
own) and per-frame total p50, the same frames on every size. The global search
(:class:`hierloc.localize.retrieval.GlobalIndex`) is timed alone at ``--search`` keyframes of random
descriptors, with the serving profile's BLAS threads (:func:`hierloc.threads.configure_threads`).

The padding's retrieval descriptors (``--padding``): ``far`` (default) draws them around the direction
opposite the real keyframes' mean, so the real queries keep retrieving the real keyframes (the same
places, the same matching: what a larger map costs, not what a confused retrieval costs; each run
reports ``padding_prior_share``, the share of prior frames that were padding, to show it held);
``random`` projects random raw descriptors with the map's PCA: in the 80 whitened dimensions of a
small map's PCA they outscore the real keyframes for most queries (issue 29: 10k keyframes localized
8 of 20 where 500 localized 15), a retrieval question, not a scale one. Real places stay real: the
padding only makes the map, its files and its global search large.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..log import get_logger

logger = get_logger("bench")

PADDING_POINTS = 100  # new points per synthetic keyframe (kitti07's map: ~108 per keyframe)


PADDINGS = ("far", "random")


def padding_global_pca(real: np.ndarray, raw: np.ndarray, mean: np.ndarray, components: np.ndarray, padding: str, rng) -> np.ndarray:
    """The padding keyframes' PCA'd global descriptors (unit rows): ``random`` projects ``raw``;
    ``far`` scatters them (0.1 of a random unit vector each) around the unit vector opposite the
    real keyframes' mean, which no real query is near."""
    from ..localize.retrieval import project

    if padding == "random":
        return project(raw, mean, components)
    if padding != "far":
        raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
    away = -np.asarray(real, np.float64).mean(axis=0)
    if not len(real) or np.linalg.norm(away) < 1e-9:
        away = np.zeros(real.shape[1])
        away[-1] = 1.0  # the last (least-variance) PCA dimension
    away /= np.linalg.norm(away)
    noise = rng.standard_normal((len(raw), real.shape[1]))
    noise /= np.linalg.norm(noise, axis=1, keepdims=True)
    rows = away + 0.1 * noise
    return (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32)


def padded_map(base, num_keyframes: int, seed: int = 0, padding: str = "far"):
    """``base`` with synthetic keyframes appended up to ``num_keyframes`` (see the module docstring)."""
    from ..localize.match_index import carried_vocabulary
    from ..map import Map

    if padding not in PADDINGS:
        raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
    extra = num_keyframes - base.num_keyframes
    if extra <= 0:
        return base
    rng = np.random.default_rng(seed)
    poses = np.repeat(np.eye(4)[None], extra, axis=0)
    poses[:, 0, 3] = 10_000.0 + 0.5 * np.arange(extra)
    points = np.column_stack(
        [np.repeat(poses[:, 0, 3], PADDING_POINTS), rng.uniform(-2, 2, extra * PADDING_POINTS), np.full(extra * PADDING_POINTS, 8.0)]
    )
    own = np.arange(extra * PADDING_POINTS)
    keyframe = own // PADDING_POINTS
    # each point seen by its keyframe and the next one (the last keyframe's by the one before)
    other = np.where(keyframe + 1 < extra, keyframe + 1, keyframe - 1)
    obs_keyframe = np.concatenate([keyframe, other]) + base.num_keyframes
    obs_point = np.concatenate([own, own]) + base.num_points
    dim, dtype = base.descriptor.dim, base.descriptor.dtype
    optional = {}
    if base.has("pca_components"):
        raw = rng.standard_normal((extra, base.pca_mean.shape[0])).astype(np.float32)
        raw /= np.linalg.norm(raw, axis=1, keepdims=True)
        optional["keyframe_global_descriptors"] = np.concatenate([np.asarray(base.keyframe_global_descriptors), raw])
        optional["pca_mean"], optional["pca_components"] = np.asarray(base.pca_mean), np.asarray(base.pca_components)
        real = np.asarray(base.keyframe_global_pca)
        optional["keyframe_global_pca"] = np.concatenate(
            [real, padding_global_pca(real, raw, np.asarray(base.pca_mean), np.asarray(base.pca_components), padding, rng)]
        )
    optional.update(_padding_retrieval_extras(base, extra, padding, rng))
    padding_descriptors = _random_descriptors(rng, len(points), dim, dtype)
    # the padding's points go to their nearest words: the padded map matches and re-ranks through the
    # vocabulary as a built one does (without it every place took exact matching, 21 instead of ~3 ms)
    optional.update(carried_vocabulary(base, added_descriptors=padding_descriptors))
    with_obs = base.has("keyframe_obs_descriptor")
    return Map.from_observations(
        keyframe_names=list(base.keyframe_names) + [f"synthetic/{k:06d}.png" for k in range(extra)],
        cameras=list(base.cameras),
        keyframe_camera=np.concatenate([np.asarray(base.keyframe_camera), np.zeros(extra, np.int32)]),
        keyframe_world_from_camera=np.concatenate([np.asarray(base.keyframe_world_from_camera), poses]),
        points_xyz=np.concatenate([np.asarray(base.points_xyz), points]),
        points_descriptor=np.concatenate([np.asarray(base.points_descriptor), padding_descriptors]),
        obs_keyframe=np.concatenate([base.observation_keyframes(), obs_keyframe]),
        obs_point=np.concatenate([np.asarray(base.keyframe_obs_point, np.int64), obs_point]),
        obs_xy=np.concatenate([np.asarray(base.keyframe_obs_xy), rng.uniform(0, 400, (len(obs_point), 2))]).astype(np.float32),
        units=base.units,
        metadata=dict(base.metadata),
        obs_descriptor=np.concatenate([np.asarray(base.keyframe_obs_descriptor), _random_descriptors(rng, len(obs_point), dim, dtype)])
        if with_obs
        else None,
        descriptor=base.descriptor,
        **optional,
    )


def _random_descriptors(rng, rows: int, dim: int, dtype) -> np.ndarray:
    """Random descriptor rows in [0, 256), drawn in ``dtype`` itself when it is uint8: drawn as int64
    and cast, a 100,000-keyframe padding's 20 million observations took 20 GB before the cast."""
    if np.dtype(dtype) == np.uint8:
        return rng.integers(0, 256, (rows, dim), dtype=np.uint8)
    return rng.integers(0, 256, (rows, dim)).astype(dtype)


def _padding_retrieval_extras(base, extra: int, padding: str, rng) -> dict:
    """The base map's thumbnail arrays with ``extra`` padding keyframes' rows (their PCA'd rows as
    :func:`padding_global_pca` makes the network's: the adaptive fusion searches both), and its own
    retrieval graph as it is: the padded map retrieves as the base map does. ``{}`` for what it lacks."""
    from ..localize.thumbnail import THUMBNAIL_DIM
    from ..map.schema import THUMBNAIL_ARRAYS

    out = {}
    if base.has("retrieval_graph_onnx"):
        out["retrieval_graph_onnx"] = np.asarray(base.retrieval_graph_onnx)
    if all(base.has(name) for name in THUMBNAIL_ARRAYS):
        raw = rng.standard_normal((extra, THUMBNAIL_DIM)).astype(np.float32)
        raw /= np.linalg.norm(raw, axis=1, keepdims=True)  # a thumbnail descriptor is L2-normalised
        mean, components = np.asarray(base.thumbnail_pca_mean), np.asarray(base.thumbnail_pca_components)
        real = np.asarray(base.keyframe_thumbnail_pca)
        out["keyframe_thumbnail"] = np.concatenate([np.asarray(base.keyframe_thumbnail), raw])
        out["thumbnail_pca_mean"], out["thumbnail_pca_components"] = mean, components
        out["keyframe_thumbnail_pca"] = np.concatenate([real, padding_global_pca(real, raw, mean, components, padding, rng)])
    return out


_CHILD = """
import json, sys, time
from hierloc.map import Map
from hierloc.build.executors import peak_rss_mb, resident_mb
from hierloc.localize.localizer import Localizer
from hierloc.stream.replay import replay
from hierloc.threads import configure_threads
from hierloc.config import load_profile
map_path, images, queries, gt, out = sys.argv[1:6]
started = time.perf_counter()
m = Map.load(map_path)
load_s = time.perf_counter() - started
after_load = resident_mb()
profile = load_profile("default")
configure_threads(profile)
localizer = Localizer(m, profile)
after_localizer = resident_mb()
report = replay(m, images, out, queries=queries, gt=gt, profile=profile, progress=False, localizer=localizer)
timing = report["timing_ms"]
print(json.dumps({"keyframes": m.num_keyframes, "points": m.num_points, "load_s": round(load_s, 3),
    "total_ms_p50": timing["total"]["p50"], "matching_ms_p50": timing.get("matching", {}).get("p50"),
    "global_search_ms_p50": timing.get("global_search", {}).get("p50"),
    "localized": report["localized"], "queries": report["queries"], "recall": report.get("recall"),
    "rss_after_load_mb": round(after_load, 1), "rss_after_localizer_mb": round(after_localizer, 1),
    "rss_end_mb": round(resident_mb(), 1), "peak_rss_mb": round(peak_rss_mb(), 1)}))
"""


def _frames(poses_file: Path) -> dict[str, tuple[list[int], float]]:
    """Each query's prior frames (in order) and total time (ms), from the child's pose records."""
    with open(poses_file) as handle:
        records = [json.loads(line) for line in handle if line.strip()]
    return {r["name"]: (list(r.get("prior_frames") or []), float(r["timings_ms"]["total"])) for r in records}


def _run_child(map_dir: Path, images_dir, query_list, gt_file, poses: Path) -> tuple[dict, dict]:
    """One fresh process on one map: its summary line and its per-query frames (:func:`_frames`)."""
    poses.unlink(missing_ok=True)
    args = [sys.executable, "-c", _CHILD, str(map_dir), str(images_dir), str(query_list), str(gt_file), str(poses)]
    done = subprocess.run(args, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"map-scale child on {map_dir.name} failed: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1]), _frames(poses)


def same_frames_p50(frames_by_size: list[list[dict]]) -> tuple[list[str], list[float]]:
    """The queries whose prior frames were the smallest map's in every run of every size, and each
    size's p50 over them of the per-query median total (over the rounds): the issue's "same frames"."""
    reference = frames_by_size[0][0]
    same = [
        name for name in reference if all(name in run and run[name][0] == reference[name][0] for runs in frames_by_size for run in runs)
    ]
    p50s = []
    for runs in frames_by_size:
        per_query = [float(np.median([run[name][1] for run in runs])) for name in same]
        p50s.append(round(float(np.median(per_query)), 3) if per_query else None)  # None: no query kept its prior frames
    return same, p50s


def search_times(
    sizes, dim: int = 256, num: int = 10, repeats: int = 50, seed: int = 0, blas_threads: int | None = None, thumbnail_dim: int = 0
) -> dict:
    """The global index's search p50 (ms) over random unit descriptors at each size, with the serving
    profile's BLAS threads (``blas_threads`` to force a count): two OpenBLAS threads on a shared
    2-core machine spent 12 ms on the product that one thread does in 0.7 (issue 29, 100k x 64).
    ``dim``: the network's raw descriptor dim; ``thumbnail_dim`` > 0 (the thumbnail's raw dim): the
    default profile's index, the network and the keyframes' thumbnails fused per query
    (:class:`hierloc.localize.thumbnail.AdaptiveIndex`); 0: the network's alone
    (:class:`hierloc.localize.retrieval.GlobalIndex`). Each database has the dims of a map of that size."""
    from threadpoolctl import threadpool_limits

    from ..config import load_profile
    from ..localize.retrieval import GlobalIndex
    from ..localize.thumbnail import AdaptiveIndex
    from ..threads import configure_threads

    profile = load_profile("default")
    threads = configure_threads(profile)["blas"]  # the serving process's (one beside the network)
    config = profile.retrieval
    rng = np.random.default_rng(seed)

    def unit(rows: np.ndarray) -> np.ndarray:
        return (rows / np.linalg.norm(rows, axis=-1, keepdims=True)).astype(np.float32)

    out = {}
    with threadpool_limits(blas_threads or threads or None, user_api="blas"):
        for size in sizes:
            # a map of this size has its PCA's dims (min of pca_dim, the keyframes and the raw descriptor's)
            dims = [min(int(config.pca_dim), size, d) for d in ((dim, thumbnail_dim) if thumbnail_dim else (dim,))]
            databases = [unit(rng.standard_normal((size, d))) for d in dims]
            index = AdaptiveIndex(*databases, config) if thumbnail_dim else GlobalIndex(databases[0], config)
            picks = rng.integers(0, size, repeats)
            queries = [unit(db[picks] + 0.01 * rng.standard_normal(db[picks].shape)) for db in databases]
            times = []
            for r in range(repeats):
                t0 = time.perf_counter()
                index.search(*(q[r] for q in queries), num)
                times.append(1000 * (time.perf_counter() - t0))
            out[str(size)] = round(float(np.median(times)), 3)
    return out


def interleaved_stages(map_dirs: list[Path], images_dir, queries, rounds: int) -> dict:
    """Every map's localizer in this one process, the same frame on each in turn (the order
    alternating), ``rounds`` times: per-stage p50 (ms) over the frames whose prior frames were the
    same on every map, and each stage's ratio of the largest map to the smallest. One process and
    one frame at a time: the machine's load falls on every size alike (the fresh processes' p50s
    above moved 0.9-1.2x between runs at a load of 9 on 2 cores)."""
    from ..config import load_profile
    from ..images import read_image
    from ..localize.localizer import Localizer
    from ..map import Map
    from ..threads import configure_threads

    profile = load_profile("default")
    configure_threads(profile)
    localizers = [Localizer(Map.load(d), profile) for d in map_dirs]
    frames = [(read_image(Path(images_dir) / name), camera) for name, camera in queries]
    timings: list[list[dict]] = [[] for _ in localizers]
    priors: list[list[tuple]] = [[] for _ in localizers]
    for r in range(rounds):
        for f, (image, camera) in enumerate(frames):
            order = range(len(localizers)) if (f + r) % 2 == 0 else reversed(range(len(localizers)))
            for i in order:
                result = localizers[i].localize(image, camera)
                timings[i].append(result.timings)
                priors[i].append(tuple(int(k) for k in result.prior_frames))
    same = [all(p[j] == priors[0][j] for p in priors) for j in range(len(priors[0]))]
    stages = {}
    if not any(same):  # no frame kept its prior frames on every map: nothing comparable
        return {"frames": len(same), "same_prior_frames": 0, "stages": stages}
    for stage in timings[0][0]:
        p50 = [float(np.median([t.get(stage, 0.0) for t, keep in zip(runs, same) if keep])) for runs in timings]
        stages[stage] = {
            "p50_ms": [round(v, 3) for v in p50],
            "ratio_largest_to_smallest": round(p50[-1] / p50[0], 3) if p50[0] > 0 else None,
        }
    return {"frames": len(same), "same_prior_frames": int(sum(same)), "stages": stages}


def pair_selection_times(sizes, num_pairs: int = 5, max_view_angle_deg: float = 60.0, plain_up_to: int = 10_000, seed: int = 0) -> dict:
    """:func:`hierloc.build.pairs.select_pairs` (seconds) on a corridor of N keyframes (0.2-0.6 m apart,
    2 m wide, views turned up to ~17 degrees), and the plain every-pair pass it replaces above
    2,048 keyframes up to ``plain_up_to`` (the same pairs, checked)."""
    import cv2

    from ..build.pairs import select_pairs

    rng = np.random.default_rng(seed)
    out = {}
    for size in sizes:
        poses = np.repeat(np.eye(4)[None], size, axis=0)
        for k in range(size):
            poses[k, :3, :3] = cv2.Rodrigues(rng.normal(scale=0.3, size=3))[0]
        poses[:, 0, 3] = np.cumsum(rng.uniform(0.2, 0.6, size))
        poses[:, 1, 3] = rng.uniform(-1, 1, size)
        t0 = time.perf_counter()
        pairs = select_pairs(poses, num_pairs, max_view_angle_deg)
        row = {"pairs": len(pairs), "seconds": round(time.perf_counter() - t0, 3)}
        if size <= plain_up_to:
            t0 = time.perf_counter()
            plain = select_pairs(poses, num_pairs, max_view_angle_deg, tree_above=size)
            row.update(plain_seconds=round(time.perf_counter() - t0, 3), same_pairs=bool(np.array_equal(plain, pairs)))
        out[str(size)] = row
    return out


def map_scale_report(dataset, sizes, search_sizes, num_queries: int = 40, padding: str = "far", repeats: int = 1, pair_sizes=()) -> dict:
    """The report (the module docstring); ``repeats``: rounds of one fresh process per size, interleaved."""
    from ..build.builder import build_map
    from ..config import load_profile
    from ..formats.dataset import dataset_queries
    from ..formats.queries import write_queries_gt, write_query_list
    from ..machine import machine_description

    map_images, images_dir, queries, gt = dataset_queries(dataset)
    queries = queries[:num_queries]
    report: dict = {"dataset": str(dataset), "queries": len(queries), "padding": padding, "load_1min_before": os.getloadavg()[0]}
    base, _ = build_map(map_images, load_profile("default"), workers=None, progress=False)
    with tempfile.TemporaryDirectory(prefix="hierloc-map-scale-") as folder:
        folder = Path(folder)
        query_list = write_query_list(folder / "queries.txt", queries)
        gt_file = write_queries_gt(folder / "gt.txt", {n: np.linalg.inv(gt[n]) for n, _ in queries})
        saved = []
        for size in sizes:
            t0 = time.perf_counter()
            padded = padded_map(base, size, padding=padding)
            padded.save(folder / f"map{size}")
            saved.append({"build_and_save_s": round(time.perf_counter() - t0, 2)})
            saved[-1]["files_mb"] = round(sum(f.stat().st_size for f in (folder / f"map{size}").iterdir()) / 2**20, 1)
            del padded
        # Rounds interleave the sizes, so a shared machine's load falls on every size alike.
        summaries: list[list[dict]] = [[] for _ in sizes]
        frames: list[list[dict]] = [[] for _ in sizes]
        for _ in range(repeats):
            for i, size in enumerate(sizes):
                summary, per_query = _run_child(folder / f"map{size}", images_dir, query_list, gt_file, folder / "p.jsonl")
                summaries[i].append(summary)
                frames[i].append(per_query)
        interleaved = (
            interleaved_stages([folder / f"map{size}" for size in sizes], images_dir, queries, repeats) if len(sizes) >= 2 else None
        )
    runs = []
    for i, size in enumerate(sizes):
        run = dict(summaries[i][-1])  # the last round's counts and recall
        for key in ("load_s", "total_ms_p50", "matching_ms_p50", "global_search_ms_p50", "peak_rss_mb", "rss_after_load_mb"):
            values = [s[key] for s in summaries[i] if s.get(key) is not None]
            run[key] = round(float(np.median(values)), 3) if values else None
        prior = [f for run_frames in frames[i] for p, _ in run_frames.values() for f in p]
        run["padding_prior_share"] = round(sum(f >= base.num_keyframes for f in prior) / max(len(prior), 1), 3)
        run.update(saved[i])
        runs.append(run)
    report["maps"] = runs
    report["rounds"] = repeats
    if len(runs) >= 2:
        report["total_p50_ratio_largest_to_smallest"] = round(runs[-1]["total_ms_p50"] / runs[0]["total_ms_p50"], 3)
        same, p50s = same_frames_p50(frames)
        report["same_frames"] = {"queries": len(same), "total_ms_p50": dict(zip(map(str, sizes), p50s))}
        if same:
            report["same_frames"]["ratio_largest_to_smallest"] = round(p50s[-1] / p50s[0], 3)
    if interleaved is not None:
        report["interleaved"] = interleaved  # per-stage, one process, the sizes frame by frame: the per-frame ratio to trust
    # the default profile's index (network and thumbnail, adaptive) for the candidates the localizer asks for
    # (the re-rank's: it reorders them with the frame's features, timed in the frames above), and the network's alone
    profile = load_profile("default")
    retrieval = profile.retrieval
    asked = max(retrieval.num_prior_frames, profile.localizer.prior_candidates, retrieval.rerank_candidates)
    fused = base.has("thumbnail_pca_components") and retrieval.thumbnail_fusion == "adaptive"
    thumb_dim = int(base.thumbnail_pca_components.shape[0]) if fused else 0
    dim = int(base.pca_components.shape[0]) if base.has("pca_components") else 256
    report["global_search"] = {"candidates": int(asked), "raw_dims": [dim, thumb_dim], "index": "adaptive" if thumb_dim else "network"}
    timed = {"dim": dim, "num": asked, "thumbnail_dim": thumb_dim}
    report["global_search_ms_p50"] = search_times(search_sizes, **timed)  # BLAS threads: the serving profile's (one)
    report["global_search_ms_p50_two_blas_threads"] = search_times(search_sizes, blas_threads=2, **timed)
    report["network_index_ms_p50"] = search_times(search_sizes, dim=dim, num=asked)
    if pair_sizes:
        report["pair_selection"] = pair_selection_times(pair_sizes)
    report["load_1min_after"] = os.getloadavg()[0]
    report["machine"] = machine_description()
    return report


def add_parsers(verbs) -> None:
    p = verbs.add_parser("map-scale", help="load time, RSS and per-frame time of a map padded to N keyframes; global search at N")
    p.add_argument("dataset", help="dataset folder (../shared/data layout): its map and queries")
    p.add_argument("--keyframes", default="500,10000", help="padded map sizes (comma-separated)")
    p.add_argument("--search", default="10000,100000", help="global search sizes (comma-separated)")
    p.add_argument("--queries", type=int, default=40, help="the first N queries, the same at every size")
    p.add_argument("--pairs", default="10000,100000", help="pair selection sizes (comma-separated; 0: none)")
    p.add_argument("--repeats", type=int, default=1, help="rounds of every size, interleaved (medians reported)")
    p.add_argument("--padding", choices=PADDINGS, default="far", help="the padding's retrieval descriptors (module docstring)")
    p.add_argument("--out", default=None, help="write the JSON report here too")
    p.set_defaults(func=cmd_map_scale)


def _sizes(text: str, what: str) -> list[int]:
    try:
        sizes = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what} {text!r}: comma-separated whole numbers") from None
    if not sizes or min(sizes) < 1:
        raise ValueError(f"{what} {text!r}: sizes must be >= 1")
    return sizes


def cmd_map_scale(args) -> int:
    from ..atomic import write_json_atomic

    if args.queries < 1:
        raise ValueError("--queries must be >= 1")
    if args.repeats < 1:
        raise ValueError("--repeats must be >= 1")
    sizes, search = _sizes(args.keyframes, "--keyframes"), _sizes(args.search, "--search")
    pairs = [] if args.pairs.strip() == "0" else _sizes(args.pairs, "--pairs")
    report = map_scale_report(args.dataset, sizes, search, args.queries, args.padding, args.repeats, pairs)
    if args.out:
        write_json_atomic(Path(args.out), report)
    print(json.dumps(report, indent=1))
    return 0
