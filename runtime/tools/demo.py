"""``hierloc demo``: the main job on a scene hierloc generates itself, no outside data needed.

1. the synthetic room of :mod:`hierloc.tools.synthetic` (30 map and 20 query frames, 640x480, exact
   ground truth) is rendered once into the cache directory;
2. its map is built once (:func:`hierloc.build.builder.build_map_from_colmap`) and cached beside it,
   one map per profile, rebuilt when the scene or the profile's feature settings change;
3. the query trajectory (another camera, other lighting) is localized against it by
   :func:`hierloc.stream.replay.replay`, with the retrieval prior when hierloc has a retrieval model and
   the map carries keyframe descriptors, otherwise with the ``all`` prior (every keyframe,
   clustered into places); accuracy against the ground truth (recall at the paper's position
   thresholds, median errors) and per-stage timing are printed. Poses, the replay report and
   the demo report go to ``CACHE/run-<profile>/`` (poses.jsonl, localization.json, report.json).

Cache directory: ``--cache CACHE`` (the hierloc cache root, like ``$HIERLOC_CACHE``) gives
``CACHE/demo``; else ``$HIERLOC_CACHE/demo``, else ``$XDG_CACHE_HOME/hierloc/demo``,
else ``~/.cache/hierloc/demo``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ..atomic import sha256_file
from ..config import Profile, load_profile, to_dict
from ..localize.retrieval import resolve_model_path
from ..log import get_logger

logger = get_logger("demo")

#: The demo scene (see :func:`hierloc.tools.synthetic.generate_scene`).
DEMO_SCENE = {"num_map_frames": 30, "num_query_frames": 20, "width": 640, "height": 480, "seed": 0}


def default_cache_dir() -> Path:
    if os.environ.get("HIERLOC_CACHE"):
        return Path(os.environ["HIERLOC_CACHE"]).expanduser() / "demo"
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]).expanduser() / "hierloc" / "demo"
    return Path("~/.cache/hierloc/demo").expanduser()


def prepare_scene(cache_dir: Path, scene: dict, rebuild: bool = False, quiet: bool = False) -> tuple[Path, float, bool]:
    """The generated scene in ``cache_dir/scene`` -> (path, seconds spent, whether generated now)."""
    from .synthetic import generate_scene, read_scene_parameters, scene_parameters

    scene_dir = cache_dir / "scene"
    wanted = scene_parameters(**scene)
    if not rebuild and read_scene_parameters(scene_dir) == wanted:
        return scene_dir, 0.0, False
    logger.info(f"generating the synthetic scene into {scene_dir} ...")
    started = time.perf_counter()
    generate_scene(scene_dir, **scene)
    return scene_dir, time.perf_counter() - started, True


def _map_key(scene: dict, profile: Profile) -> dict:
    # What the cached map depends on: the scene, the profile's feature settings, and the
    # retrieval model and PCA size its keyframe descriptors come from.
    return {
        "scene": dict(scene),
        "features": to_dict(profile)["features"],
        # what the map holds beyond the features (per-observation descriptors since issue 8)
        "map": "observation-descriptors",
        "retrieval": {
            "model": profile.retrieval.model,
            "pca_dim": profile.retrieval.pca_dim,
            "model_sha256": retrieval_model_sha256(profile),
        },
    }


def prepare_map(cache_dir: Path, scene_dir: Path, scene: dict, profile: Profile, rebuild: bool = False, quiet: bool = False):
    """The scene's map in ``cache_dir/map-<profile>`` -> (Map, build stats, seconds, whether built now)."""
    from ..build.builder import build_map_from_colmap
    from ..map import Map, MapError

    map_dir = cache_dir / f"map-{profile.name}"
    key = _map_key(scene, profile)
    if not rebuild and map_dir.exists():
        try:
            cached = Map.load(map_dir)
            if cached.metadata.get("demo") == json.loads(json.dumps(key)):
                return cached, dict(cached.metadata.get("build", {}).get("stats", {})), 0.0, False
            logger.info(f"the cached map {map_dir} was built for another scene or profile: rebuilding")
        except MapError as error:
            logger.info(f"the cached map is unusable ({error}): rebuilding")
    logger.info(f"building the map into {map_dir} ...")
    started = time.perf_counter()
    built, stats = build_map_from_colmap(scene_dir / "map", scene_dir / "images", profile, progress=not quiet)
    built.metadata["demo"] = key
    built.save(map_dir)
    return Map.load(map_dir), stats, time.perf_counter() - started, True


def retrieval_model_sha256(profile: Profile) -> str | None:
    """sha256 of the profile's retrieval model, or None when hierloc has none (the map cache
    depends on it: a map built without descriptors is rebuilt once a model appears)."""
    try:
        path = resolve_model_path(profile.retrieval.model, profile.retrieval)
    except FileNotFoundError:
        return None
    return sha256_file(path)


def make_localizer(map, profile: Profile):
    """A localizer with the retrieval prior when it can run on this map, else the ``all`` prior.
    Returns (localizer, prior name, why retrieval is not used or "")."""
    from ..localize.localizer import Localizer
    from ..threads import configure_threads

    configure_threads(profile.replace(localizer={"prior": "retrieval"}))
    try:
        return Localizer(map, profile.replace(localizer={"prior": "retrieval"})), "retrieval", ""
    except ValueError as error:  # no model, or a map without keyframe descriptors
        return Localizer(map, profile.replace(localizer={"prior": "all"})), "all", str(error)


def run_demo(cache_dir=None, profile="default", rebuild: bool = False, scene: dict | None = None, quiet: bool = False) -> dict:
    """Generate (once), build (once), localize, and return the report (also printed)."""
    started = time.perf_counter()
    cache_dir = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    profile = profile if isinstance(profile, Profile) else load_profile(profile)
    scene = {**DEMO_SCENE, **(scene or {})}
    cache_dir.mkdir(parents=True, exist_ok=True)

    scene_dir, generate_s, generated = prepare_scene(cache_dir, scene, rebuild, quiet)
    built_map, build_stats, build_s, built = prepare_map(cache_dir, scene_dir, scene, profile, rebuild or generated, quiet)
    from ..atomic import write_json_atomic
    from ..stream.replay import replay

    localizer, prior, why = make_localizer(built_map, profile)
    run_dir = cache_dir / f"run-{profile.name}"
    t0 = time.perf_counter()
    localization = replay(
        built_map,
        scene_dir / "images",
        run_dir / "poses.jsonl",
        queries=scene_dir / "queries_with_intrinsics.txt",
        gt=scene_dir / "queries_gt.txt",
        prior=prior,
        profile=localizer.profile,
        report_path=run_dir / "localization.json",
        progress=not quiet,
        localizer=localizer,
    )
    localize_s = time.perf_counter() - t0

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
        "localization": localization,
        "wall_s": {
            "generate": round(generate_s, 2),
            "build": round(build_s, 2),
            "localize": round(localize_s, 2),
            "total": round(time.perf_counter() - started, 2),
        },
        "cached": {"scene": not generated, "map": not built},
    }
    write_json_atomic(run_dir / "report.json", report)
    if not quiet:
        print(format_report(report))
    return report


def format_report(report: dict) -> str:
    loc = report["localization"]
    m = report["map"]
    scene = report["scene"]
    lines = [
        f"scene: {scene['num_map_frames']} map + {scene['num_query_frames']} query frames, "
        f"{scene['width']}x{scene['height']} ({'cached' if report['cached']['scene'] else 'generated'}) in {report['cache_dir']}",
    ]
    if m["median_reprojection_error_px"] is not None:
        lines.append(
            f"map: {m['keyframes']} keyframes, {m['points']} points, mean track {m['mean_track_length']:.2f}, "
            f"median reprojection error {m['median_reprojection_error_px']:.3f} px"
        )
    else:
        lines.append(f"map: {m['keyframes']} keyframes, {m['points']} points")
    lines.append(f"prior: {report['prior']}" + (f" (retrieval not used: {report['prior_note']})" if report["prior_note"] else ""))
    lines.append(f"localized: {loc['localized']}/{loc['queries']}")
    recall = loc.get("recall") or {}
    lines.append("recall: " + ", ".join(f"{100 * v:.0f}% within {k}" for k, v in recall.items()))
    if loc.get("median_position_error_m") is not None:
        lines.append(
            f"median error: {100 * loc['median_position_error_m']:.2f} cm, {loc['median_rotation_error_deg']:.3f} deg (localized queries)"
        )
    timing = {k: v for k, v in loc["timing_ms"].items() if v["p95"] > 0}
    lines.append("per frame, ms p50/p95: " + ", ".join(f"{k} {v['p50']:.1f}/{v['p95']:.1f}" for k, v in timing.items()))
    wall = report["wall_s"]
    lines.append(
        f"wall time: generate {wall['generate']:.1f} s, build map {wall['build']:.1f} s, "
        f"localize {wall['localize']:.1f} s, total {wall['total']:.1f} s"
    )
    return "\n".join(lines)
