"""``hierloc-bench compare``: hierloc settings and the hloc-style reference on the same frames.

``hierloc-bench compare DIR|demo [--prior retrieval oracle] [--methods SPEC ...]
[--foreign DIR ...] [--out report.json]``

Every method sees the same queries and, per query and prior, the **same prior frames**
(retrieval on the map's keyframe descriptors, computed once per query and timed once; or the
oracle: the keyframes nearest the ground-truth pose). Methods run interleaved, query by query,
in an order rotated per query, so a noisy shared CPU affects them alike.

A method SPEC is ``hloc`` (:mod:`hierloc.eval.hloc`, skipped with the reason when pycolmap is
missing) or ``PROFILE[,section.key=value...]``: a shipped profile or YAML file with overrides,
e.g. ``paper,pose.solver=usac,pose.reprojection_error_px=12``; ``build.num_pairs=10,
build.max_view_angle_deg=30`` is hloc's pairing. The map a method needs (its ``features`` and
``build`` sections) is built once per dataset and cached under ``$HIERLOC_CACHE/compare``. ``--foreign DIR`` also localizes DIR's
queries against this map (another scene: every pose is wrong) and reports the share localized.

Per method: localized, recall at the dataset thresholds (:func:`default_thresholds`), median
errors, p50/p95 per stage. hierloc's ``total_with_retrieval`` adds the retrieval time of that
query (network + global search); the reference's total has none. One JSON document.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from ..threads import configure_threads

#: Issue 8's comparison: the reference, hierloc before (``paper``) and after (``default``), and
#: each option changed alone on top of ``paper``.
DEFAULT_METHODS = (
    "hloc",
    "paper",
    "default",
    # each option alone on top of the paper's pipeline
    "paper,matching.descriptors=observations",
    "paper,features.root_sift=true",
    "paper,pose.solver=usac,pose.reprojection_error_px=12,pose.refine_anneal_px=1.5",
    "paper,localizer.place_loop=pooled",
    "paper,matching.rule=mutual",
    "paper,build.num_pairs=10,build.max_view_angle_deg=30",
    # each option taken back out of the default
    "default,features.root_sift=false",
    "default,matching.rule=ratio",
    "default,localizer.place_loop=first",
    "default,localizer.place_loop=best",
    "default,pose.reprojection_error_px=8",
    "default,pose.reprojection_error_px=4",
    "default,matching.descriptors=observations",
    "default,build.num_pairs=10,build.max_view_angle_deg=30",
)


def add_parsers(verbs) -> None:
    p = verbs.add_parser("compare", help="hierloc settings vs the hloc-style reference, same prior frames, interleaved")
    p.add_argument(
        "dataset",
        help="dataset folder (layout of ../shared/data, or kapture), or 'demo' (the synthetic room), or 'synthetic_long'",
    )
    p.add_argument("--prior", nargs="+", default=["retrieval", "oracle"], choices=["retrieval", "oracle"])
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), help="method specs (see the module doc)")
    p.add_argument("--num-prior", type=int, default=10)
    p.add_argument("--foreign", nargs="*", default=[], help="other datasets whose queries should NOT localize here")
    p.add_argument("--thresholds", type=float, nargs="+", default=None)
    p.add_argument("--max-queries", type=int, default=0, help="only the first N queries (0: all)")
    p.add_argument("--out", default=None)
    p.set_defaults(func=cmd_compare)


@dataclasses.dataclass
class Method:
    spec: str
    profile: object = None  # hierloc Profile (None for hloc)
    runner: object = None
    skipped: str = ""

    @property
    def is_hloc(self) -> bool:
        return self.spec == "hloc"


def parse_method(spec: str) -> Method:
    from ..config import load_profile

    if spec == "hloc":
        return Method(spec)
    name, *overrides = spec.split(",")
    sections: dict = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        section, dot, field = key.partition(".")
        if not sep or not dot:
            raise ValueError(f"method {spec!r}: expected section.key=value, got {item!r}")
        sections.setdefault(section, {})[field] = yaml.safe_load(value)
    profile = load_profile(name)
    if sections:
        profile = profile.replace(**sections)
    return Method(spec, profile)


def cache_root() -> Path:
    base = os.environ.get("HIERLOC_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "hierloc")
    return Path(base).expanduser() / "compare"


def dataset_dir(name: str) -> Path:
    if name == "synthetic_long":
        from .sequence import long_sequence

        return long_sequence()[0]
    if name != "demo":
        return Path(name)
    from ..tools.demo import DEMO_SCENE, default_cache_dir, prepare_scene

    scene_dir, _, _ = prepare_scene(default_cache_dir(), DEMO_SCENE, quiet=True)
    return scene_dir


def map_for(root: Path, map_images, profile, retrieval: bool):
    """The map of ``root`` for this profile's ``features`` and ``build`` sections (cached)."""
    from ..build.builder import build_map
    from ..config import to_dict
    from ..map import Map, MapError

    settings = to_dict(profile)
    key = {
        "dataset": str(root.resolve()),
        "features": settings["features"],
        "build": settings["build"],
        "retrieval": retrieval,
        "format": "issue8-v1",
    }
    digest = __import__("hashlib").sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    path = cache_root() / f"{root.name}-{digest}"
    if path.exists():
        try:
            return Map.load(path)
        except MapError:
            pass
    built, _ = build_map(map_images, profile, progress=False, retrieval=retrieval)
    built.save(path)
    return Map.load(path)


def _summary(records: list[dict], thresholds, retrieval_ms: list[float] | None) -> dict:
    from ..metrics import accuracy, timing_summary

    errors = [r["position_error_m"] for r in records if r["success"]]
    rotation = [r["rotation_error_deg"] for r in records if r["success"]]
    recall, _ = accuracy(errors, len(records), thresholds)
    timings = [dict(r["timings_ms"]) for r in records]
    summary = timing_summary(timings)
    pnp = np.array([t.get("pnp", 0.0) for t in timings])
    totals = np.array([t.get("total", 0.0) for t in timings])
    if retrieval_ms is not None:
        with_retrieval = totals + np.asarray(retrieval_ms)
        summary["total_with_retrieval"] = {
            "p50": round(float(np.percentile(with_retrieval, 50)), 3),
            "p95": round(float(np.percentile(with_retrieval, 95)), 3),
        }
    summary["pnp"] = {"p50": round(float(np.percentile(pnp, 50)), 3), "p95": round(float(np.percentile(pnp, 95)), 3)}
    return {
        "queries": len(records),
        "localized": sum(1 for r in records if r["success"]),
        "recall": recall,
        "median_position_error_m": float(np.median(errors)) if errors else None,
        "median_rotation_error_deg": float(np.median(rotation)) if rotation else None,
        "mean_places_tried": float(np.mean([r["places_tried"] for r in records])) if records else 0.0,
        "position_error_m": {r["name"]: r.get("position_error_m") for r in records},
        "timing_ms": summary,
    }


def _prepare(root, map_images, parsed, base_profile, base_map) -> dict:
    """Each method's map (the base map when its features and build match) and runner; a method
    that cannot run gets ``skipped``. Returns the maps' sizes per method."""
    from ..config import to_dict
    from ..eval import hloc
    from ..localize.localizer import Localizer

    build_s = {}
    for m in parsed:
        if m.is_hloc:
            ok, why = hloc.available()
            if ok:
                m.runner = hloc.HlocReference(base_map, [path for _, path, _, _ in map_images], base_profile)
            else:
                m.skipped = why
            continue
        same = all(to_dict(m.profile)[k] == to_dict(base_profile)[k] for k in ("features", "build"))
        the_map = base_map if same else map_for(root, map_images, m.profile, retrieval=False)
        stats = (the_map.metadata.get("build") or {}).get("stats") or {}
        build_s[m.spec] = {
            "points": the_map.num_points,
            "observations": the_map.num_observations,
            "build_time_s": stats.get("build_time_s"),
        }
        try:
            m.runner = Localizer(the_map, m.profile.replace(localizer={"prior": "oracle"}), prior_source=None)
        except ValueError as error:
            m.skipped = str(error)
    return build_s


def _run_prior(prior_name, queries, images, parsed, frames_of, gt, thresholds, progress, load) -> dict:
    """Every active method on every query with one prior's frames (``frames_of(name, image)`` ->
    (frames, retrieval ms)), interleaved: the method order rotates by one per query."""
    import psutil

    from ..geometry import pose_error

    active = [m for m in parsed if not m.skipped]
    records = {m.spec: [] for m in active}
    retrieval_ms = []
    for qi, (name, _, camera) in enumerate(queries):
        load.append(psutil.getloadavg()[0])
        frames, ms = frames_of(name, images[name])
        retrieval_ms.append(ms)
        for m in active[qi % len(active) :] + active[: qi % len(active)]:
            result = m.runner.localize(images[name], camera, prior_frames=frames)
            record = {"name": name, **result.to_dict()}
            if result.success:
                record["position_error_m"], record["rotation_error_deg"] = pose_error(result.world_from_camera, gt[name])
            records[m.spec].append(record)
    rows = {}
    for m in parsed:
        if m.skipped:
            rows[m.spec] = {"skipped": m.skipped}
            continue
        row = rows[m.spec] = _summary(records[m.spec], thresholds, None if m.is_hloc else retrieval_ms)
        if progress:
            brief = {"prior": prior_name, "method": m.spec, "localized": row["localized"], "recall": row["recall"]}
            brief.update(total_p50=row["timing_ms"]["total"]["p50"], pnp_p95=row["timing_ms"]["pnp"]["p95"])
            print(json.dumps(brief), file=sys.stderr)
    return {"retrieval_ms_p50": float(np.median(retrieval_ms)), "methods": rows}


def _foreign_share(foreign, active, retrieval, base_map, num_prior) -> dict:
    """Localized share of other datasets' queries (which should not localize against this map)."""
    from ..formats.dataset import load_dataset
    from ..images import read_image

    rows = {}
    for other in foreign:
        other_root = dataset_dir(other)
        _, other_queries, _ = load_dataset(other_root)
        counts = {m.spec: 0 for m in active}
        for name, path, camera in other_queries:
            image = read_image(path)
            if retrieval is not None:
                frames = retrieval.prior_frames(image, num_prior)
            else:
                frames = np.arange(min(num_prior, base_map.num_keyframes), dtype=np.int32)
            for m in active:
                counts[m.spec] += bool(m.runner.localize(image, camera, prior_frames=frames).success)
        rows[str(other_root)] = {
            "queries": len(other_queries),
            "localized_share": {k: v / max(len(other_queries), 1) for k, v in counts.items()},
        }
    return rows


def compare_report(
    dataset: str,
    priors=("retrieval", "oracle"),
    methods=DEFAULT_METHODS,
    num_prior: int = 10,
    foreign=(),
    thresholds=None,
    progress: bool = True,
    max_queries: int = 0,
) -> dict:
    from ..config import load_profile
    from ..eval.evaluate import default_thresholds
    from ..formats.dataset import load_dataset
    from ..images import read_image
    from ..localize.priors import make_prior_source, oracle_prior_frames
    from ..machine import machine_description

    root = dataset_dir(dataset)
    map_images, queries, gt = load_dataset(root)
    queries = [q for q in queries if q[0] in gt]
    if not queries:
        raise ValueError(f"{root}: no query with ground truth")
    if max_queries > 0:
        queries = queries[:max_queries]
    parsed = [parse_method(spec) for spec in methods]
    # The map that gives the retrieval prior (and the reference's map): the default profile's.
    base_profile = load_profile("default")
    configure_threads(base_profile)
    base_map = map_for(root, map_images, base_profile, retrieval=True)
    if base_map.keyframe_names != [name for name, _, _, _ in map_images]:
        raise ValueError(f"{root}: cached map keyframes differ from the dataset's")
    build_s = _prepare(root, map_images, parsed, base_profile, base_map)
    retrieval, retrieval_error = None, ""
    if "retrieval" in priors:
        try:
            retrieval = make_prior_source("retrieval", base_map, base_profile)
        except (ValueError, OSError) as error:
            retrieval_error = str(error)

    def retrieved(name, image):
        frames = retrieval.prior_frames(image, num_prior)
        return frames, float(retrieval.last_timings.get("network", 0.0)) + float(retrieval.last_timings.get("global_search", 0.0))

    def oracle(name, image):
        return oracle_prior_frames(base_map, gt[name], num_prior), 0.0

    thresholds = tuple(float(t) for t in thresholds) if thresholds else default_thresholds(base_map)
    images = {name: read_image(path) for name, path, _ in queries}
    load, results = [], {}
    for prior_name in priors:
        if prior_name == "retrieval" and retrieval is None:
            results[prior_name] = {"skipped": retrieval_error}
            continue
        frames_of = retrieved if prior_name == "retrieval" else oracle
        results[prior_name] = _run_prior(prior_name, queries, images, parsed, frames_of, gt, thresholds, progress, load)
    active = [m for m in parsed if not m.skipped]
    return {
        "machine": machine_description(),
        "load_average_1min": {
            "min": float(np.min(load)) if load else None,
            "median": float(np.median(load)) if load else None,
            "max": float(np.max(load)) if load else None,
        },
        "dataset": str(root),
        "queries": len(queries),
        "thresholds_m": list(thresholds),
        "maps": build_s,
        "hloc_lifted_fraction": next((m.runner.lifted_fraction for m in active if m.is_hloc), None),
        "priors": results,
        "foreign": _foreign_share(foreign, active, retrieval, base_map, num_prior),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def cmd_compare(args) -> int:
    report = compare_report(
        args.dataset, args.prior, args.methods, args.num_prior, args.foreign, args.thresholds, max_queries=args.max_queries
    )
    print(json.dumps(report, indent=1))
    if args.out:
        from ..atomic import write_json_atomic

        write_json_atomic(Path(args.out), report)
    return 0
