"""``hierloc demo``: the main job on a scene hierloc generates itself, no outside data needed.

1. the synthetic room of :mod:`hierloc.synthetic` (30 map and 20 query frames, 640x480, exact
   ground truth) is rendered once into the cache directory;
2. its map is built once (:func:`hierloc.build.build_map_from_colmap`) and cached beside it,
   one map per profile, rebuilt when the scene or the profile's feature settings change;
3. the query trajectory (another camera, other lighting) is localized against it with the
   retrieval prior when hierloc has one and the map carries keyframe descriptors, otherwise with
   the ``all`` prior (every keyframe, clustered into places); accuracy against the ground truth
   and per-stage timing are printed.

Cache directory: ``--cache``, else ``$HIERLOC_CACHE/demo``, else ``$XDG_CACHE_HOME/hierloc/demo``,
else ``~/.cache/hierloc/demo``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .config import Profile, load_profile, to_dict

#: The demo scene (see :func:`hierloc.synthetic.generate_scene`).
DEMO_SCENE = {"num_map_frames": 30, "num_query_frames": 20, "width": 640, "height": 480, "seed": 0}
#: (position metres, rotation degrees): the room is 10 x 8 m and its ground truth is exact.
THRESHOLDS = ((0.01, 0.5), (0.05, 2.0), (0.25, 5.0))


def default_cache_dir() -> Path:
    if os.environ.get("HIERLOC_CACHE"):
        return Path(os.environ["HIERLOC_CACHE"]).expanduser() / "demo"
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]).expanduser() / "hierloc" / "demo"
    return Path("~/.cache/hierloc/demo").expanduser()


def _say(message: str, quiet: bool) -> None:
    if not quiet:
        print(message, flush=True)


def prepare_scene(cache_dir: Path, scene: dict, rebuild: bool = False, quiet: bool = False) -> tuple[Path, float, bool]:
    """The generated scene in ``cache_dir/scene`` -> (path, seconds spent, whether generated now)."""
    from .synthetic import _scene_parameters, generate_scene, read_scene_parameters

    scene_dir = cache_dir / "scene"
    wanted = _scene_parameters(**scene)
    if not rebuild and read_scene_parameters(scene_dir) == wanted:
        return scene_dir, 0.0, False
    _say(f"generating the synthetic scene into {scene_dir} ...", quiet)
    started = time.perf_counter()
    generate_scene(scene_dir, **scene)
    return scene_dir, time.perf_counter() - started, True


def _map_key(scene: dict, profile: Profile) -> dict:
    # What the cached map depends on: the scene and the profile's feature settings.
    return {"scene": dict(scene), "features": to_dict(profile)["features"]}


def prepare_map(cache_dir: Path, scene_dir: Path, scene: dict, profile: Profile, rebuild: bool = False,
                quiet: bool = False):
    """The scene's map in ``cache_dir/map-<profile>`` -> (Map, build stats, seconds, whether built now)."""
    from .build import build_map_from_colmap
    from .map import Map, MapError

    map_dir = cache_dir / f"map-{profile.name}"
    key = _map_key(scene, profile)
    if not rebuild and map_dir.exists():
        try:
            cached = Map.load(map_dir)
            if cached.metadata.get("demo") == json.loads(json.dumps(key)):
                return cached, dict(cached.metadata.get("build", {}).get("stats", {})), 0.0, False
            _say(f"the cached map {map_dir} was built for another scene or profile: rebuilding", quiet)
        except MapError as error:
            _say(f"the cached map is unusable ({error}): rebuilding", quiet)
    _say(f"building the map into {map_dir} ...", quiet)
    started = time.perf_counter()
    built, stats = build_map_from_colmap(scene_dir / "map", scene_dir / "images", profile, progress=not quiet)
    built.metadata["demo"] = key
    built.save(map_dir)
    return Map.load(map_dir), stats, time.perf_counter() - started, True


def choose_prior(map, profile: Profile) -> tuple[str, str]:
    """("retrieval", "") when it can run on this map, else ("all", why not)."""
    from .priors import retrieval_available

    available, why = retrieval_available()
    if not available:
        return "all", why
    if not (map.has("keyframe_global_pca") or map.has("keyframe_global_descriptors")):
        return "all", "the map has no keyframe global descriptors"
    return "retrieval", ""


def accuracy(errors: np.ndarray, num_queries: int, thresholds=THRESHOLDS) -> dict:
    """Recall at each (metres, degrees) threshold over all queries (failures count as misses)
    and median errors over the localized ones. ``errors``: Nx2, inf for a failed query."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1, 2)
    localized = np.isfinite(errors).all(axis=1)
    recall = {
        f"{metres * 100:g}cm_{degrees:g}deg": float(
            ((errors[:, 0] <= metres) & (errors[:, 1] <= degrees)).sum() / max(num_queries, 1)
        )
        for metres, degrees in thresholds
    }
    return {
        "queries": int(num_queries),
        "localized": int(localized.sum()),
        "recall": recall,
        "median_position_error_m": float(np.median(errors[localized, 0])) if localized.any() else None,
        "median_rotation_error_deg": float(np.median(errors[localized, 1])) if localized.any() else None,
        "max_position_error_m": float(errors[localized, 0].max()) if localized.any() else None,
    }


def localize_queries(map, scene_dir: Path, profile: Profile, prior: str, run_dir: Path, quiet: bool = False) -> dict:
    """Localize every query of the scene; returns per-query errors and per-stage timings."""
    from .colmap import load_dataset_queries, load_queries_gt
    from .features import read_image
    from .geometry import pose_error
    from .localizer import Localizer

    queries = load_dataset_queries(scene_dir)
    ground_truth = load_queries_gt(scene_dir / "queries_gt.txt")
    localizer = Localizer(map, profile.replace(localizer={"prior": prior}))
    errors = np.full((len(queries), 2), np.inf)
    timings: dict[str, list[float]] = {}
    run_dir.mkdir(parents=True, exist_ok=True)
    lines = []
    for i, (name, camera) in enumerate(queries):
        result = localizer.localize(read_image(scene_dir / "images" / name), camera)
        if result.success:
            errors[i] = pose_error(result.world_from_camera, ground_truth[name])
        for stage, ms in result.timings.items():
            timings.setdefault(stage, []).append(ms)
        lines.append(json.dumps({"name": name, **result.to_dict(),
                                 "position_error_m": float(errors[i, 0]) if result.success else None,
                                 "rotation_error_deg": float(errors[i, 1]) if result.success else None}))
    temp = run_dir / ".poses.jsonl.tmp"
    temp.write_text("\n".join(lines) + "\n")
    os.replace(temp, run_dir / "poses.jsonl")
    return {"names": [n for n, _ in queries], "errors": errors, "timings_ms": timings}


def run_demo(cache_dir=None, profile="default", rebuild: bool = False, scene: dict | None = None,
             quiet: bool = False) -> dict:
    """Generate (once), build (once), localize, and return the report (also printed)."""
    started = time.perf_counter()
    cache_dir = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    profile = profile if isinstance(profile, Profile) else load_profile(profile)
    scene = {**DEMO_SCENE, **(scene or {})}
    cache_dir.mkdir(parents=True, exist_ok=True)

    scene_dir, generate_s, generated = prepare_scene(cache_dir, scene, rebuild, quiet)
    built_map, build_stats, build_s, built = prepare_map(cache_dir, scene_dir, scene, profile, rebuild or generated, quiet)
    prior, why = choose_prior(built_map, profile)
    if why:
        _say(f"prior: all keyframes ({why})", quiet)

    t0 = time.perf_counter()
    run = localize_queries(built_map, scene_dir, profile, prior, cache_dir / f"run-{profile.name}", quiet)
    localize_s = time.perf_counter() - t0

    stage_ms = {stage: float(np.median(v)) for stage, v in run["timings_ms"].items() if np.max(v) > 0}
    report = {
        "cache_dir": str(cache_dir),
        "scene": scene,
        "map": {
            "keyframes": built_map.num_keyframes,
            "points": built_map.num_points,
            "mean_track_length": float(built_map.track_lengths().mean()) if built_map.num_points else 0.0,
            "median_reprojection_error_px": build_stats.get("median_reprojection_error_px"),
        },
        "prior": prior,
        "prior_note": why,
        "accuracy": accuracy(run["errors"], len(run["names"])),
        "median_stage_ms": stage_ms,
        "wall_s": {
            "generate": round(generate_s, 2),
            "build": round(build_s, 2),
            "localize": round(localize_s, 2),
            "total": round(time.perf_counter() - started, 2),
        },
        "cached": {"scene": not generated, "map": not built},
    }
    with open(cache_dir / f"run-{profile.name}" / "report.json", "w") as handle:
        json.dump(report, handle, indent=1)
    if not quiet:
        print(format_report(report))
    return report


def format_report(report: dict) -> str:
    acc = report["accuracy"]
    m = report["map"]
    lines = [
        f"scene: {report['scene']['num_map_frames']} map + {report['scene']['num_query_frames']} query frames "
        f"({'cached' if report['cached']['scene'] else 'generated'}) in {report['cache_dir']}",
        f"map: {m['keyframes']} keyframes, {m['points']} points, mean track {m['mean_track_length']:.2f}, "
        f"median reprojection error {m['median_reprojection_error_px']:.3f} px"
        if m["median_reprojection_error_px"] is not None
        else f"map: {m['keyframes']} keyframes, {m['points']} points",
        f"prior: {report['prior']}" + (f" ({report['prior_note']})" if report["prior_note"] else ""),
        f"localized: {acc['localized']}/{acc['queries']}",
        "recall: " + ", ".join(f"{k.replace('_', ' / ')} {100 * v:.0f}%" for k, v in acc["recall"].items()),
    ]
    if acc["median_position_error_m"] is not None:
        lines.append(
            f"median error: {100 * acc['median_position_error_m']:.2f} cm, {acc['median_rotation_error_deg']:.3f} deg"
        )
    lines.append("median per frame (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in report["median_stage_ms"].items()))
    wall = report["wall_s"]
    lines.append(
        f"wall time: generate {wall['generate']:.1f} s, build {wall['build']:.1f} s, "
        f"localize {wall['localize']:.1f} s, total {wall['total']:.1f} s"
    )
    return "\n".join(lines)


def cli_demo(args) -> int:
    report = run_demo(args.cache, args.profile, rebuild=bool(getattr(args, "rebuild", False)))
    return 0 if report["accuracy"]["localized"] > 0 else 1
