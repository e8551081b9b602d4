"""``hierloc evaluate``: every localization method on the same map and queries, one report.

``hierloc evaluate --map MAP --images DIR --queries LIST --gt GT --methods all --out DIR
[--thresholds M ...] [--profile P] [--resume]``

* methods: :mod:`hierloc.eval.methods` (``direct_freak``, ``mnv_freak``, ``mnv_sift``,
  ``perfect_sift``, ``direct_sift``, ``mnv_sift_stream`` (the queries in the list's order as one
  tracked stream: run it on a sequence's queries), ``hloc``); ``all`` is every one that can run here, the
  others are listed in the report with the reason;
* queries and ground truth as :mod:`hierloc.stream.replay` reads them (``queries_with_intrinsics.txt`` +
  ``queries_gt.txt``, or a kapture ``query/`` folder for both);
* the methods are **interleaved frame by frame** (each query is run by every method before the
  next), so their times are measured under the same machine load;
* written under ``--out``: ``<method>/poses.jsonl`` (replay's records, one line per query,
  flushed as it is done; ``timestamp`` is the query's index in the list) and
  ``<method>/trajectory.tum`` (``timestamp tx ty tz qx qy qz qw``, world_from_camera, localized
  queries only), ``report.json``, ``report.md`` and ``report.html`` (the table, the plots and the 3D view
  of every method's poses in one self-contained page; :mod:`hierloc.eval.report`), ``cdf.png`` and
  ``topview.png`` (:mod:`hierloc.eval.plots`; with the extra ``[plot]``);
* ``--resume`` keeps the records already in each ``poses.jsonl`` and runs the rest.

Thresholds default by scene scale: 5 / 10 / 25 cm,
or 2 / 5 / 10 mm for an object-scale map (points within 0.5 m).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..log import Progress, get_logger
from ..threads import configure_threads

log = get_logger("evaluate")

METRIC_THRESHOLDS_M = (0.05, 0.1, 0.25)
OBJECT_THRESHOLDS_M = (0.002, 0.005, 0.01)
OBJECT_SCALE_M = 0.5  # map points within this of their median: an object, not a room or a street


def default_thresholds(map) -> tuple[float, ...]:
    """Object-scale thresholds when the map's points lie within ``OBJECT_SCALE_M`` of their median."""
    points = np.asarray(map.points_xyz)
    if len(points) == 0:
        return METRIC_THRESHOLDS_M
    spread = np.percentile(np.linalg.norm(points - np.median(points, axis=0), axis=1), 95)
    return OBJECT_THRESHOLDS_M if spread < OBJECT_SCALE_M else METRIC_THRESHOLDS_M


def load_queries(queries, gt) -> tuple[list, dict]:
    """``([(name, Camera)], {name: world_from_camera})`` from paths (or already loaded values)."""
    from ..formats.kapture import read_kapture
    from ..formats.queries import load_dataset_queries, load_queries_gt

    if isinstance(queries, (str, os.PathLike)):
        if (Path(queries) / "sensors").is_dir():
            queries = [(r.name, r.camera) for r in read_kapture(queries, require_poses=False)]
        else:
            queries = load_dataset_queries(queries)
    if isinstance(gt, (str, os.PathLike)):
        if (Path(gt) / "sensors").is_dir():
            gt = {r.name: r.world_from_camera for r in read_kapture(gt, require_poses=False)}
        else:
            gt = load_queries_gt(gt)
    return list(queries), dict(gt)


def _load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def _make_methods(ids, map, profile, explicit: bool):
    """(localizers by method id, skipped: id -> why). A method that cannot run is in the report
    with the reason (a warning when it was asked for by name)."""
    from .methods import METHODS

    localizers, skipped = {}, {}
    for method_id in ids:
        method = METHODS[method_id]
        ok, why = method.available(map)
        if not ok:
            skipped[method_id] = why
            (log.warning if explicit else log.info)("%s skipped: %s", method_id, why)
            continue
        try:
            localizers[method_id] = method.make(map, profile)
        except (ValueError, OSError) as error:  # e.g. the retrieval model is missing
            skipped[method_id] = str(error)
            log.warning("%s skipped: %s", method_id, error)
    return localizers, skipped


def _run_interleaved(localizers, profile, queries, gt, images_dir: Path, out_dir: Path, resume: bool, progress: bool) -> dict:
    """Every method on every query, frame by frame; each record fsync'ed to
    ``<method>/poses.jsonl`` as it is made (``resume`` keeps the done ones). A query whose image
    cannot be read gets a failed record in every method (``bad input: ...``), and the run goes on."""
    from contextlib import ExitStack

    from ..formats.inputs import inside_folder
    from ..images import read_image
    from ..stream.sequence import PoseLog, run_frame
    from ..stream.tracking import stream_stamp
    from .methods import METHODS

    # What each method's records name as their profile and prior (schema-1 context).
    owners = {m: SimpleNamespace(profile=profile.replace(localizer={"prior": METHODS[m].prior})) for m in localizers}
    index_of = {n: i for i, (n, _) in enumerate(queries)}
    with ExitStack() as stack:
        # each resumed record checked (schema 1, its pose and errors), naming the line (issue 23); a bad
        # frame's record has no place counts (it never reached the localizer)
        logs = {m: stack.enter_context(PoseLog(out_dir / m / "poses.jsonl", resume, truth=True, required=("inliers",))) for m in localizers}
        todo = sum(1 for m in localizers for n, _ in queries if n not in logs[m])
        bar = Progress(todo, "evaluate", enabled=progress, logger=log)
        for name_, camera in queries:
            pending = [m for m in localizers if name_ not in logs[m]]
            if not pending:
                continue
            try:  # read once for every method
                image, problem = read_image(inside_folder(images_dir, name_, "--images"), profile.features.max_image_pixels), ""
            except ValueError as error:
                image, problem = None, f"bad input: {error}"
            truth, index = gt[name_], index_of[name_]
            for method_id in pending:
                if METHODS[method_id].stream:  # one camera's stream: the query's capture time
                    stamp = stream_stamp(name_, index, profile.stream.frame_interval_s)
                    localize = lambda image, m=method_id, s=stamp: localizers[m](image, camera, truth, stamp=s)  # noqa: E731
                else:
                    localize = lambda image, m=method_id: localizers[m](image, camera, truth)  # noqa: E731
                load = None if image is None else (lambda: image)
                record, _ = run_frame(owners[method_id], index, name_, localize, load, truth, with_errors=True, problem=problem)
                logs[method_id].write(record)
                bar.update(1, f"{method_id} {name_}")
    kept = {m: {r["name"]: r for r in logs[m].records if r["name"] in index_of} for m in localizers}
    return kept


def _summaries(ids, skipped, records, queries, thresholds, out_dir: Path) -> dict:
    """Per method: the report's summary and failures, and its ``trajectory.tum``."""
    from ..formats.tum import write_tum
    from ..stream.summary import stream_summary
    from .report import summarize

    results = {}
    for method_id in ids:
        if method_id in skipped:
            results[method_id] = {"skipped": skipped[method_id]}
            continue
        rows = [records[method_id][n] for n, _ in queries]
        results[method_id] = summarize(rows, thresholds)
        results[method_id]["failures"] = {r["name"]: r["reason"] for r in rows if not r["success"]}
        if any(r.get("tracking_state") for r in rows):  # a tracked stream
            results[method_id]["stream"] = stream_summary(rows)
        write_tum(
            out_dir / method_id / "trajectory.tum",
            [(r["frame"], np.array(r["world_from_camera"])) for r in rows if r["success"]],
            comment=f"hierloc evaluate, method {method_id}; timestamp = index of the query in the query list",
        )
    return results


def _add_prior_recall(results, localizers, map, profile, records, queries, gt, images_dir) -> None:
    """Each method's place and prior recall (issue 32, :mod:`hierloc.eval.prior_recall`)."""
    from .methods import METHODS
    from .prior_recall import format_prior_recall, method_prior_recall

    measures = method_prior_recall(map, profile, {m: METHODS[m].prior for m in localizers}, records, queries, gt, images_dir)
    for method_id, measure in measures.items():
        results[method_id]["prior_recall"] = measure
        log.info(
            "%s prior (%s): used %s; ranking %s",
            method_id,
            measure["source"],
            format_prior_recall(measure.get("used", {})) or "-",
            format_prior_recall(measure.get("ranking", {})) or "-",
        )


def evaluate(
    map,
    images_dir,
    queries,
    gt,
    out_dir,
    methods=("all",),
    thresholds=None,
    profile="default",
    resume: bool = False,
    progress: bool = True,
    plots: bool = True,
    name: str = "",
) -> dict:
    """Run the methods, write everything under ``out_dir``; returns the report (``report.json``).

    ``map``: a :class:`hierloc.map.Map` or its path; ``queries``/``gt``: paths (see
    :func:`load_queries`) or ``[(name, Camera)]`` / ``{name: world_from_camera}``.
    """
    from ..atomic import write_json_atomic, write_text_atomic
    from ..config import load_profile
    from ..formats.inputs import check_number, check_outputs
    from ..machine import machine_description
    from ..map import Map
    from .methods import METHODS, PAPER_RECALL_0_1M, resolve_methods
    from .report import html_report, markdown_report

    images_dir = Path(images_dir)
    out_dir = Path(out_dir)
    if not images_dir.is_dir():
        raise ValueError(f"{images_dir}: image folder not found")
    # --out is never inside a map (the next map build there would delete it), nor an input
    read = [("--images", images_dir)] + [
        (k, Path(v)) for k, v in (("--map", map), ("--queries", queries), ("--gt", gt)) if isinstance(v, (str, os.PathLike))
    ]
    check_outputs([("--out", out_dir)], read)
    for threshold in thresholds or ():
        check_number(threshold, "--thresholds", 0, strict=True)
    if isinstance(profile, (str, os.PathLike)):
        profile = load_profile(profile)
    configure_threads(profile)  # the base profile's policy, for every method
    if not isinstance(map, Map):
        map = Map.load(map)
    queries, gt = load_queries(queries, gt)
    without_truth = [n for n, _ in queries if n not in gt]
    if without_truth:
        raise ValueError(
            f"{len(without_truth)} queries have no ground truth (first: {without_truth[0]!r}); evaluate needs it for every query"
        )
    if not queries:
        raise ValueError("no queries to evaluate")
    thresholds = tuple(check_number(t, "--thresholds", 0, strict=True) for t in thresholds) if thresholds else default_thresholds(map)
    ids = resolve_methods(methods)
    explicit = "all" not in list(methods)
    load_start = _load_average()

    localizers, skipped = _make_methods(ids, map, profile, explicit)
    records = _run_interleaved(localizers, profile, queries, gt, images_dir, out_dir, resume, progress)
    results = _summaries(ids, skipped, records, queries, thresholds, out_dir)
    _add_prior_recall(results, localizers, map, profile, records, queries, gt, images_dir)
    report = {
        "name": name,
        "machine": machine_description(),
        "load_average": {"start": load_start, "end": _load_average()},
        "map": map.summary(),
        "profile": profile.name,
        "queries": len(queries),
        "thresholds_m": list(thresholds),
        "interleaved": True,
        "titles": {m: METHODS[m].title for m in ids},
        "paper_recall_0_1m": {m: PAPER_RECALL_0_1M[m] for m in ids if m in PAPER_RECALL_0_1M},
        "methods": results,
    }
    written = {}
    if plots:
        written = write_plots(report, records, map, queries, gt, out_dir)
    report["plots"] = written
    write_json_atomic(out_dir / "report.json", report)
    write_text_atomic(out_dir / "report.md", markdown_report(report, {k: Path(v).name for k, v in written.items() if v}))
    view = ""
    if plots:  # report.html: the table, the plots and the 3D view in one self-contained page (issue 30)
        from .plots import poses_view

        view, why = poses_view(map, {m: records[m] for m in report["methods"] if "skipped" not in report["methods"][m]}, report["titles"])
        if why:
            log.warning("report.html without its 3D view: %s", why)
    write_text_atomic(out_dir / "report.html", html_report(report, written, view))
    return report


def write_plots(report: dict, records: dict, map, queries, gt, out_dir: Path) -> dict:
    """``cdf.png`` and ``topview.png`` under ``out_dir``; ``{}`` (and a log line) without matplotlib."""
    from .plots import plot_cdf, plot_topview, plots_available

    ok, why = plots_available()
    if not ok:
        log.warning("no plots: %s", why)
        return {}
    ran = [m for m in report["methods"] if "skipped" not in report["methods"][m]]
    if not ran:
        return {}
    titles = report["titles"]
    errors = {titles[m]: [r["position_error_m"] for r in records[m].values() if r["success"]] for m in ran}
    totals = {titles[m]: len(queries) for m in ran}
    name = report.get("name") or ""
    cdf = plot_cdf(errors, totals, out_dir / "cdf.png", report["thresholds_m"], title=f"{name}: position error, cumulative".strip(": "))
    shown = "mnv_sift" if "mnv_sift" in ran else ran[0]
    points = [{"position": gt[n][:3, 3], "error_m": records[shown][n]["position_error_m"]} for n, _ in queries]
    middle = report["thresholds_m"][len(report["thresholds_m"]) // 2]
    top = plot_topview(map, points, out_dir / "topview.png", middle, title=f"{name} top view: {titles[shown]}".strip())
    return {"cdf": str(cdf), "topview": str(top)}


# --- command line --------------------------------------------------------------------------------
def add_arguments(p) -> None:
    from .methods import METHOD_IDS

    p.add_argument("--map", required=True, help="a hierloc map (hierloc map build; with FREAK for the FREAK methods)")
    p.add_argument("--images", required=True, help="folder the query names are relative to")
    p.add_argument("--queries", required=True, help="queries_with_intrinsics.txt, or a kapture query/ folder")
    p.add_argument("--gt", required=True, help="queries_gt.txt (camera_from_world, as COLMAP), or a kapture query/ folder")
    p.add_argument(
        "--methods",
        nargs="+",
        default=["all"],
        metavar="METHOD",
        help=f"method ids ({', '.join(METHOD_IDS)}) or all (default: every one that can run here)",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=None,
        metavar="M",
        help="position thresholds in metres (default: 0.05 0.1 0.25, or 0.002 0.005 0.01 for an object-scale map)",
    )
    p.add_argument("--profile", default="default")
    p.add_argument("--name", default="", help="a title for the report (e.g. the dataset)")
    p.add_argument("--resume", action="store_true", help="keep the queries already in each method's poses.jsonl")
    p.add_argument("--no-plots", action="store_true")


def cmd_evaluate(args) -> int:
    report = evaluate(
        args.map,
        args.images,
        args.queries,
        args.gt,
        args.out,
        methods=args.methods,
        thresholds=args.thresholds,
        profile=args.profile,
        resume=args.resume,
        plots=not args.no_plots,
        name=args.name,
    )
    print(
        json.dumps(
            {
                m: (
                    {"skipped": r["skipped"]}
                    if "skipped" in r
                    else {
                        "localized": r["localized"],
                        "recall": r["recall"],
                        "total_ms_p50": r["total_ms_p50"],
                        # of the prior frames the method used (the report has its source's ranking too)
                        "place_recall": r.get("prior_recall", {}).get("used", {}).get("place_recall"),
                    }
                )
                for m, r in report["methods"].items()
            }
        )
    )
    print(f"hierloc: wrote {Path(args.out) / 'report.md'}", file=sys.stderr)
    return 0
