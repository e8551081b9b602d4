"""``hierloc-bench baselines``: the paper's comparison (Sarlin et al. 2018, Table 4) on one dataset.

``hierloc-bench baselines DIR [--map MAP] [--methods ID ...|all] [--thresholds M ...]
[--out report.json] [--work DIR]``

A thin front of ``hierloc evaluate`` (:mod:`hierloc.eval.evaluate`): it reads a dataset folder
of ``../shared/data`` (the COLMAP layout: ``map/``, ``images/``, ``queries_with_intrinsics.txt``,
``queries_gt.txt``; or a kapture one: ``mapping/`` and ``query/``), builds the map from the known
poses when ``--map`` is not given (``--save-map`` keeps it), and runs :func:`evaluate` on every
query with ground truth. The methods and their one implementation each are in
:mod:`hierloc.eval.methods`; the report (recall and precision at the thresholds, median
errors, Table 2 statistics, p50 / p95 per stage) in :mod:`hierloc.eval.report`. Prints the
JSON report, the machine first; the per-query poses, trajectories and plots go to ``--work``.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from ..eval.evaluate import (
    METRIC_THRESHOLDS_M,
    OBJECT_SCALE_M,
    OBJECT_THRESHOLDS_M,
    default_thresholds,
    evaluate,
)
from ..eval.methods import METHOD_IDS
from ..formats.dataset import dataset_queries

__all__ = [
    "METHOD_IDS",
    "METRIC_THRESHOLDS_M",
    "OBJECT_SCALE_M",
    "OBJECT_THRESHOLDS_M",
    "add_parsers",
    "baselines_report",
    "default_thresholds",
]


def add_parsers(verbs) -> None:
    p = verbs.add_parser("baselines", help="the paper's methods and the hloc-style reference on a dataset (hierloc evaluate)")
    p.add_argument("dataset", help="dataset folder (COLMAP layout of ../shared/data, or kapture mapping/ + query/)")
    p.add_argument("--map", default=None, help="an existing hierloc map with points_freak (default: build one)")
    p.add_argument("--save-map", default=None, help="write the map built from the dataset here (refused with --map)")
    p.add_argument("--profile", default="default")
    p.add_argument("--methods", nargs="+", default=["all"], choices=[*METHOD_IDS, "all"])
    p.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=None,
        help="recall thresholds in metres (default: by scene scale, see hierloc evaluate)",
    )
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("--work", default=None, help="evaluate's output folder (poses, trajectories, plots; default: a temporary one)")
    p.set_defaults(func=cmd_baselines)


# --- the dataset ---------------------------------------------------------------------------------
def dataset_map(root, map_images, profile, map=None, save_map=None, progress: bool = True):
    """``(Map, source, build seconds)``: ``map`` (a Map or a path) or one built from the known poses."""
    from ..build.builder import build_map
    from ..map import Map

    started = time.perf_counter()
    source = str(map) if isinstance(map, (str, Path)) else ("given" if map is not None else "built")
    if map is None:
        # FREAK per point for the Direct+FREAK baseline: an evaluation map (build.freak is off by default)
        map, _ = build_map(map_images, profile.replace(build={"freak": True}), progress=progress, retrieval=True)
        if save_map:
            map.save(save_map)
    elif not isinstance(map, Map):
        map = Map.load(map)
    return map, source, round(time.perf_counter() - started, 2)


# --- the entry function --------------------------------------------------------------------------
def baselines_report(
    dataset, map=None, profile="default", methods=("all",), thresholds=None, save_map=None, progress: bool = True, work=None
) -> dict:
    """The report of :func:`hierloc.eval.evaluate.evaluate` on a dataset folder, with the map's origin."""
    from ..config import load_profile

    root = Path(dataset)
    if isinstance(profile, str):
        profile = load_profile(profile)
    map_images, images_dir, queries, gt = dataset_queries(root)
    map, source, build_s = dataset_map(root, map_images, profile, map, save_map, progress)
    with tempfile.TemporaryDirectory(prefix="hierloc-baselines-") as temporary:
        report = evaluate(
            map,
            images_dir,
            queries,
            gt,
            Path(work or temporary),
            methods=methods,
            thresholds=thresholds,
            profile=profile,
            progress=progress,
            plots=work is not None,
            name=root.name,
        )
    report["dataset"] = str(root)
    report["map"] = {"source": source, **report["map"], "build_s": build_s}
    return report


def cmd_baselines(args) -> int:
    from .options import refuse_ignored

    refuse_ignored(args, "baselines")
    report = baselines_report(args.dataset, args.map, args.profile, args.methods, args.thresholds, args.save_map, work=args.work)
    print(json.dumps(report, indent=1))
    if args.out:
        from ..atomic import write_json_atomic

        write_json_atomic(Path(args.out), report)
    return 0
