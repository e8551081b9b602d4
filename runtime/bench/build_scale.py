"""``hierloc-bench build-scale``: map building at N images, per executor and worker count (issue 22).

``hierloc-bench build-scale [--dataset ../shared/data/tum_rpy] --n 500,2000 --runs local:1,local:2,ray:2
[--repeats 3]``: the dataset's map images tiled into N keyframes (copy ``c`` of the dataset moved
``--spacing`` metres along x, each pose jittered by ``--jitter-deg`` / ``--jitter-m``; the images are
symbolic links to the dataset's files, in a temporary folder, never copies), then per repeat every
run back to back (``hierloc map build`` in a fresh process, a fresh ``--work``), so that the shared
machine's load hits them alike. Reported per run: wall time, seconds per stage, the tasks' own
seconds per stage, task counts, the peak RSS of the driver and of the largest worker, points, pairs;
per N: the median ratio of each run to the first (ratios of runs back to back), whether every map
array's sha256 is the same on every run, and time per image against the smallest N; and an
estimate (labelled as one) of a ``--estimate-images`` build on ``--nodes`` x ``--cores-per-node``
from the measured per-task seconds of the largest N. The 1-minute load is recorded before each run.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..atomic import write_json_atomic
from ..log import get_logger
from ..machine import machine_description

logger = get_logger("bench")
PARALLEL_STAGES = ("features", "match", "wide_pairs", "triangulate")  # task stages, any number of workers
STAGE_KEYS = ("features_s", "matching_s", "tracks_s", "union_find_s", "triangulation_s", "assembly_s", "build_time_s")


def add_parsers(verbs) -> None:
    p = verbs.add_parser("build-scale", help="map building at N images: time per stage, memory, workers, Ray (issue 22)")
    p.add_argument("--dataset", default=None, help="dataset folder with map/ and images/ (default: ../shared/data/tum_rpy)")
    p.add_argument("--n", default="500", help="comma-separated image counts (default: %(default)s)")
    p.add_argument("--runs", default="local:1,local:2", help="comma-separated EXECUTOR:WORKERS (default: %(default)s; e.g. ray:2)")
    p.add_argument("--repeats", type=int, default=1, help="repeats of every run at each N, back to back (default: %(default)s)")
    p.add_argument("--spacing", type=float, default=100.0, help="metres between copies of the dataset (default: %(default)s)")
    p.add_argument("--jitter-deg", type=float, default=0.01, help="rotation jitter per pose, degrees (default: %(default)s)")
    p.add_argument("--jitter-m", type=float, default=0.0005, help="position jitter per pose, metres (default: %(default)s)")
    p.add_argument("--no-retrieval", action="store_true", help="build without the global descriptors")
    p.add_argument("--profile", default="default")
    p.add_argument("--estimate-images", type=int, default=100_000)
    p.add_argument("--nodes", type=int, default=16)
    p.add_argument("--cores-per-node", type=int, default=16)
    p.add_argument("--out", default=None, help="write the JSON report here too (it always goes to stdout)")
    p.set_defaults(func=cmd_build_scale)


def default_dataset() -> Path:
    root = Path(os.environ.get("HIERLOC_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "data"))
    return root / "tum_rpy"


def parse_runs(text: str) -> list[tuple[str, int]]:
    runs = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        executor, _, workers = item.partition(":")
        if executor not in ("local", "ray") or not workers.isdigit() or int(workers) < 1:
            raise ValueError(f"--runs: {item!r} is not EXECUTOR:WORKERS (local:2, ray:2)")
        runs.append((executor, int(workers)))
    if not runs:
        raise ValueError("--runs: no run given")
    return runs


def parse_counts(text: str) -> list[int]:
    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--n: expected comma-separated image counts, got {text!r}") from None
    if not counts or min(counts) < 2:
        raise ValueError(f"--n: image counts must be >= 2, got {text!r}")
    return counts


def tiled_dataset(dataset: Path, num: int, folder: Path, spacing: float, jitter_deg: float, jitter_m: float, seed: int = 0) -> Path:
    """A COLMAP model of ``num`` keyframes in ``folder``: copies of the dataset's map images
    (``cCCC/NAME``, symbolic links), copy c moved ``c * spacing`` along x, every pose jittered."""
    from ..formats.colmap import ColmapImage, ColmapModel, read_model, write_model
    from ..geometry import pose_to_qt

    model = read_model(dataset / "map")
    originals = [image for _, image in sorted(model.images.items())]
    if not originals:
        raise ValueError(f"{dataset / 'map'}: no images")
    rng = np.random.default_rng(seed)
    images = {}
    for index in range(num):
        copy, source = divmod(index, len(originals))
        original = originals[source]
        world_from_camera = np.linalg.inv(original.camera_from_world)
        axis = rng.normal(size=3)
        angle = np.radians(jitter_deg) * rng.normal()
        import cv2

        rotation, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)
        world_from_camera[:3, :3] = rotation @ world_from_camera[:3, :3]
        world_from_camera[:3, 3] += rng.normal(scale=jitter_m, size=3) + np.array([copy * spacing, 0.0, 0.0])
        name = f"c{copy:04d}/{original.name}"
        link = folder / "images" / name
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.exists():
            link.symlink_to((dataset / "images" / original.name).resolve())
        qvec, tvec = pose_to_qt(np.linalg.inv(world_from_camera))
        images[index + 1] = ColmapImage(index + 1, qvec, tvec, original.camera_id, name)
    write_model(ColmapModel(model.cameras, images, {}), folder / "map")
    return folder


def load1() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0]) if Path("/proc/loadavg").exists() else float("nan")


def run_build(folder: Path, executor: str, workers: int, profile: str, retrieval: bool) -> dict:
    """``hierloc map build`` of the tiled dataset in a fresh process with a fresh --work."""
    with tempfile.TemporaryDirectory(prefix="hierloc-scale-run-") as scratch:
        out = Path(scratch) / "map"
        command = [
            sys.executable,
            "-m",
            "hierloc.cli.main",
            "map",
            "build",
            "--colmap",
            str(folder / "map"),
            "--images",
            str(folder / "images"),
        ]
        command += ["--out", str(out), "--work", str(Path(scratch) / "work"), "--executor", executor, "--workers", str(workers)]
        command += ["--profile", profile, "-q"] + ([] if retrieval else ["--no-retrieval"])
        before = load1()
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.perf_counter()
        finished = subprocess.run(command, capture_output=True, text=True)
        wall = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        # CPU seconds of the processes the build waited for: the whole work with --workers 1, the
        # driver alone otherwise (a forkserver's and Ray's workers are not its children); the
        # tasks' own CPU seconds are task_cpu_seconds_* on any executor
        cpu = (after.ru_utime - usage.ru_utime) + (after.ru_stime - usage.ru_stime)
        if finished.returncode != 0:
            raise RuntimeError(f"build-scale: {' '.join(command)} failed ({finished.returncode}): {finished.stderr[-2000:]}")
        manifest = json.loads((out / "manifest.json").read_text())
    stats = manifest["metadata"]["build"]["stats"]
    keep = [k for k in stats if k in STAGE_KEYS or k.startswith(("tasks_", "task_seconds_", "task_cpu_seconds_")) or k.endswith("_rss_mb")]
    return {
        "executor": executor,
        "workers": workers,
        "load1_before": before,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        **{k: stats[k] for k in keep if k != "tasks_retried"},
        "retried": len(stats.get("tasks_retried", [])),
        "points": stats.get("points"),
        "pairs": stats.get("pairs"),
        "arrays_sha256": {name: entry for name, entry in sorted(manifest["arrays"].items())},
    }


def _task_cpu(run: dict) -> float:
    return sum(v for k, v in run.items() if k.startswith("task_cpu_seconds_"))


def estimate(run: dict, num: int, target: int, nodes: int, cores: int, smaller: tuple | None = None) -> dict:
    """A ``target``-image build on ``nodes`` x ``cores`` from one run's per-task seconds: the task
    stages spread over every core, the serial parts (tracks, assembly) linear in N from the slope
    between ``smaller`` (run, N) and ``run`` (their fixed part, numba's compile-cache load, left
    out), or per image from ``run`` alone. An estimate: it leaves out data transfer, stragglers and
    a cluster's start-up."""
    # CPU seconds where measured (a loaded machine inflates a task's wall seconds), else wall
    kind = "task_cpu_seconds_" if any(k.startswith("task_cpu_seconds_") for k in run) else "task_seconds_"
    parallel = sum(run.get(f"{kind}{stage}", 0.0) for stage in PARALLEL_STAGES)
    serial = run.get("tracks_s", 0.0) + run.get("assembly_s", 0.0)
    per_image = serial / num
    if smaller is not None and smaller[1] < num:
        small_serial = smaller[0].get("tracks_s", 0.0) + smaller[0].get("assembly_s", 0.0)
        per_image = max((serial - small_serial) / (num - smaller[1]), 0.0)
    parallel_s, serial_s = parallel * target / num / (nodes * cores), per_image * target
    return {
        "label": "estimate (not measured)",
        "images": target,
        "nodes": nodes,
        "cores_per_node": cores,
        "from_run": f"{run['executor']}:{run['workers']} at N={num}",
        "task_core_seconds_per_image": round(parallel / num, 4),
        "parallel_stages_s": round(parallel_s, 1),
        "serial_stages_s": round(serial_s, 1),
        "total_s": round(parallel_s + serial_s, 1),
        "total_h": round((parallel_s + serial_s) / 3600, 2),
    }


def summarise(results: dict, runs: list, counts: list) -> dict:
    label = [f"{e}:{w}" for e, w in runs]
    summary = {}
    first_per_image = {}
    for num in counts:
        entries = results[num]
        per_run = {name: [r for r in entries if f"{r['executor']}:{r['workers']}" == name] for name in label}
        row = {}
        for name, rows in per_run.items():
            per_image = float(np.median([r["wall_s"] for r in rows])) / num * 1000
            first_per_image.setdefault(name, per_image)
            row[name] = {
                "wall_s_median": float(np.median([r["wall_s"] for r in rows])),
                "ms_per_image": round(per_image, 1),
                "ms_per_image_vs_smallest_n": round(per_image / first_per_image[name], 3),
                "driver_cpu_ms_per_image": round(float(np.median([r["cpu_s"] for r in rows])) / num * 1000, 1),
                # the tasks' CPU per image: the work, whatever the load kept it waiting
                "task_cpu_ms_per_image": round(float(np.median([_task_cpu(r) for r in rows])) / num * 1000, 1),
                "driver_peak_rss_mb": max(r.get("driver_peak_rss_mb", 0) for r in rows),
                "worker_peak_rss_mb": max(r.get("worker_peak_rss_mb", 0) for r in rows),
            }
        base = per_run[label[0]]
        for name in label[1:]:
            ratios = [b["wall_s"] / a["wall_s"] for a, b in zip(base, per_run[name])]
            row[f"{name} / {label[0]}"] = {"median": round(float(np.median(ratios)), 3), "each": [round(r, 3) for r in ratios]}
        hashes = [r["arrays_sha256"] for r in entries]
        row["maps_identical"] = all(h == hashes[0] for h in hashes)
        row["pairs_per_image"] = round(entries[0]["pairs"] / num, 2)
        summary[str(num)] = row
    return summary


def cmd_build_scale(args) -> int:
    dataset = Path(args.dataset) if args.dataset else default_dataset()
    if not (dataset / "map").is_dir() or not (dataset / "images").is_dir():
        raise ValueError(f"--dataset {dataset}: expected map/ and images/ (the layout of ../shared/data)")
    runs, counts = parse_runs(args.runs), parse_counts(args.n)
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="hierloc-scale-") as scratch:
        for num in counts:
            folder = tiled_dataset(dataset, num, Path(scratch) / f"n{num}", args.spacing, args.jitter_deg, args.jitter_m)
            results[num] = []
            for repeat in range(args.repeats):
                for executor, workers in runs:
                    logger.info("build-scale: N=%d %s:%d, repeat %d (load %.2f)", num, executor, workers, repeat + 1, load1())
                    result = run_build(folder, executor, workers, args.profile, not args.no_retrieval)
                    result.update(n=num, repeat=repeat)
                    logger.info("build-scale: %.1f s, %.1f ms per image", result["wall_s"], result["wall_s"] / num * 1000)
                    results[num].append(result)
            shutil.rmtree(folder, ignore_errors=True)
    largest, smallest = max(counts), min(counts)
    serial_runs = [r for r in results[largest] if r["workers"] == 1] or results[largest]
    small_runs = [r for r in results[smallest] if r["workers"] == serial_runs[0]["workers"]]
    report = {
        "machine": machine_description(),
        "dataset": str(dataset),
        "counts": counts,
        "runs": [f"{e}:{w}" for e, w in runs],
        "repeats": args.repeats,
        "summary": summarise(results, runs, counts),
        "estimate": estimate(
            serial_runs[0],
            largest,
            args.estimate_images,
            args.nodes,
            args.cores_per_node,
            (small_runs[0], smallest) if small_runs else None,
        ),
        "results": [{k: v for k, v in r.items() if k != "arrays_sha256"} for num in counts for r in results[num]],
    }
    if args.out:
        write_json_atomic(args.out, report)
    print(json.dumps(report, indent=1))
    return 0
