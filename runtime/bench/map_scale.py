"""``hierloc-bench map-scale DATASET``: a building's size (issue 29, item 5) on this machine.

The dataset's map (known poses) is padded with synthetic keyframes far from it (a corridor 10 km away:
``PADDING_POINTS`` new points per keyframe, each seen by two keyframes, random descriptors, random
global descriptors projected with the map's PCA) up to each ``--keyframes`` count; each padded map is
saved and then, in a fresh process, loaded (every sha256 checked), made into a localizer and used to
localize the dataset's queries with the retrieval prior: load time, peak RSS and per-frame total p50,
the same frames on every size. The global search (:class:`hierloc.localize.retrieval.GlobalIndex`) is timed alone
at ``--search`` keyframes of random descriptors. Real places stay real: the padding only makes the
map, its files and its global search large.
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


def padded_map(base, num_keyframes: int, seed: int = 0):
    """``base`` with synthetic keyframes appended up to ``num_keyframes`` (see the module docstring)."""
    from ..localize.retrieval import project
    from ..map import Map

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
    indptr = np.asarray(base.keyframe_obs_indptr)
    optional = {}
    if base.has("pca_components"):
        raw = rng.standard_normal((extra, base.pca_mean.shape[0])).astype(np.float32)
        raw /= np.linalg.norm(raw, axis=1, keepdims=True)
        optional["keyframe_global_descriptors"] = np.concatenate([np.asarray(base.keyframe_global_descriptors), raw])
        optional["pca_mean"], optional["pca_components"] = np.asarray(base.pca_mean), np.asarray(base.pca_components)
        optional["keyframe_global_pca"] = np.concatenate(
            [np.asarray(base.keyframe_global_pca), project(raw, base.pca_mean, base.pca_components)]
        )
    with_obs = base.has("keyframe_obs_descriptor")
    return Map.from_observations(
        keyframe_names=list(base.keyframe_names) + [f"synthetic/{k:06d}.png" for k in range(extra)],
        cameras=list(base.cameras),
        keyframe_camera=np.concatenate([np.asarray(base.keyframe_camera), np.zeros(extra, np.int32)]),
        keyframe_world_from_camera=np.concatenate([np.asarray(base.keyframe_world_from_camera), poses]),
        points_xyz=np.concatenate([np.asarray(base.points_xyz), points]),
        points_descriptor=np.concatenate([np.asarray(base.points_descriptor), rng.integers(0, 256, (len(points), dim)).astype(dtype)]),
        obs_keyframe=np.concatenate([np.repeat(np.arange(base.num_keyframes), np.diff(indptr)), obs_keyframe]),
        obs_point=np.concatenate([np.asarray(base.keyframe_obs_point, np.int64), obs_point]),
        obs_xy=np.concatenate([np.asarray(base.keyframe_obs_xy), rng.uniform(0, 400, (len(obs_point), 2))]).astype(np.float32),
        units=base.units,
        metadata=dict(base.metadata),
        obs_descriptor=np.concatenate([np.asarray(base.keyframe_obs_descriptor), rng.integers(0, 256, (len(obs_point), dim)).astype(dtype)])
        if with_obs
        else None,
        descriptor=base.descriptor,
        **optional,
    )


_CHILD = """
import json, sys, time
t0 = time.perf_counter()
from hierloc.map import Map
from hierloc.build.executors import peak_rss_mb
from hierloc.stream.replay import replay
from hierloc.threads import configure_threads
from hierloc.config import load_profile
map_path, images, queries, gt, out = sys.argv[1:6]
started = time.perf_counter()
m = Map.load(map_path)
load_s = time.perf_counter() - started
profile = load_profile("default")
configure_threads(profile)
report = replay(m, images, out, queries=queries, gt=gt, profile=profile, progress=False)
print(json.dumps({"keyframes": m.num_keyframes, "points": m.num_points, "load_s": round(load_s, 3),
    "total_ms_p50": report["timing_ms"]["total"]["p50"], "global_search_ms_p50": report["timing_ms"].get("global_search", {}).get("p50"),
    "localized": report["localized"], "queries": report["queries"], "recall": report.get("recall"),
    "peak_rss_mb": round(peak_rss_mb(), 1)}))
"""


def search_times(sizes, dim: int = 256, num: int = 10, repeats: int = 50, seed: int = 0) -> dict:
    """GlobalIndex.search p50 (ms) over random unit descriptors at each size."""
    from ..config import load_profile
    from ..localize.retrieval import GlobalIndex

    rng = np.random.default_rng(seed)
    out = {}
    for size in sizes:
        descriptors = rng.standard_normal((size, dim)).astype(np.float32)
        descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
        index = GlobalIndex(descriptors, load_profile("default").retrieval)
        queries = descriptors[rng.integers(0, size, repeats)] + 0.01 * rng.standard_normal((repeats, dim)).astype(np.float32)
        times = []
        for q in queries:
            t0 = time.perf_counter()
            index.search(q / np.linalg.norm(q), num)
            times.append(1000 * (time.perf_counter() - t0))
        out[str(size)] = round(float(np.median(times)), 3)
    return out


def map_scale_report(dataset, sizes, search_sizes, num_queries: int = 40) -> dict:
    from ..build.builder import build_map
    from ..config import load_profile
    from ..formats.dataset import dataset_queries
    from ..formats.queries import write_queries_gt, write_query_list
    from ..machine import machine_description

    map_images, images_dir, queries, gt = dataset_queries(dataset)
    queries = queries[:num_queries]
    report: dict = {"dataset": str(dataset), "queries": len(queries), "load_1min_before": os.getloadavg()[0]}
    base, _ = build_map(map_images, load_profile("default"), workers=None, progress=False)
    with tempfile.TemporaryDirectory(prefix="hierloc-map-scale-") as folder:
        folder = Path(folder)
        query_list = write_query_list(folder / "queries.txt", queries)
        gt_file = write_queries_gt(folder / "gt.txt", {n: np.linalg.inv(gt[n]) for n, _ in queries})
        runs = []
        for size in sizes:
            t0 = time.perf_counter()
            padded = padded_map(base, size)
            padded.save(folder / f"map{size}")
            save_s = time.perf_counter() - t0
            size_mb = sum(f.stat().st_size for f in (folder / f"map{size}").iterdir()) / 2**20
            del padded
            args = [
                sys.executable,
                "-c",
                _CHILD,
                str(folder / f"map{size}"),
                str(images_dir),
                str(query_list),
                str(gt_file),
                str(folder / "p.jsonl"),
            ]
            done = subprocess.run(args, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"map-scale child at {size} keyframes failed: {done.stderr[-2000:]}")
            run = json.loads(done.stdout.strip().splitlines()[-1])
            run.update(build_and_save_s=round(save_s, 2), files_mb=round(size_mb, 1))
            runs.append(run)
            (folder / "p.jsonl").unlink(missing_ok=True)
            import shutil

            shutil.rmtree(folder / f"map{size}")
    report["maps"] = runs
    if len(runs) >= 2:
        report["total_p50_ratio_largest_to_smallest"] = round(runs[-1]["total_ms_p50"] / runs[0]["total_ms_p50"], 3)
    report["global_search_ms_p50"] = search_times(search_sizes)
    report["load_1min_after"] = os.getloadavg()[0]
    report["machine"] = machine_description()
    return report


def add_parsers(verbs) -> None:
    p = verbs.add_parser("map-scale", help="load time, RSS and per-frame time of a map padded to N keyframes; global search at N")
    p.add_argument("dataset", help="dataset folder (../shared/data layout): its map and queries")
    p.add_argument("--keyframes", default="500,10000", help="padded map sizes (comma-separated)")
    p.add_argument("--search", default="10000,100000", help="global search sizes (comma-separated)")
    p.add_argument("--queries", type=int, default=40, help="the first N queries, the same at every size")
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
    report = map_scale_report(args.dataset, _sizes(args.keyframes, "--keyframes"), _sizes(args.search, "--search"), args.queries)
    if args.out:
        write_json_atomic(Path(args.out), report)
    print(json.dumps(report, indent=1))
    return 0
