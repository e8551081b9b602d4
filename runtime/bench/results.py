"""``hierloc-bench results --out docs/``: regenerate ``docs/RESULTS.md`` and its plots.

For each dataset of ``../shared/data`` with queries (herzjesu, templering, kitti_b,
virtual_gallery, and the two larger maps kitti07 and tum_rpy), and for ``synthetic_long`` when it
is named in ``--datasets`` (the long synthetic recording of ``hierloc-bench synthetic``, rendered
into the cache the first time): build the map from the known poses (``--reuse-maps`` takes the one
built last time from the cache), run ``hierloc evaluate`` with every method that can run here
(:func:`hierloc.bench.baselines.baselines_report`), and write one page: the machine, the table of
each dataset, its ``cdf.png`` and ``topview.png`` (under ``OUT/results/<dataset>/``), and where
the ordering of the methods agrees with the paper's Table 4; for the larger maps (``--latency``) a
frame's cost against a plain SIFT (:func:`hierloc.bench.latency.latency_report`, issue 31). The
evaluation's own files (poses, trajectories, report.json) stay in the cache: ``$HIERLOC_CACHE/results/<dataset>/``.
"""

from __future__ import annotations

import datetime
import os
import shutil
from pathlib import Path

from ..log import get_logger

log = get_logger("bench")

DATASETS = ("herzjesu", "templering", "kitti_b", "virtual_gallery", "kitti07", "tum_rpy", "tum_rpy_split")
#: Datasets hierloc renders itself into the cache (not in ../shared/data): see :func:`dataset_root`.
GENERATED = ("synthetic_long",)
PAPER_ORDER = ("mnv_freak", "direct_freak", "mnv_sift", "perfect_sift")  # Table 4 at 0.1 m, worst first
COMMAND = "hierloc-bench results --out docs/"
#: the datasets whose map is also timed against a plain SIFT (``hierloc-bench latency``, issue 31): the larger ones
LATENCY = ("kitti07", "tum_rpy", "tum_rpy_split")


def add_parsers(verbs) -> None:
    p = verbs.add_parser("results", help="regenerate docs/RESULTS.md: evaluate every method on the shared datasets")
    p.add_argument("--out", required=True, help="docs folder: RESULTS.md and results/<dataset>/*.png are written there")
    p.add_argument("--data", default=None, help="the shared data folder (default: $HIERLOC_DATA or ../shared/data)")
    p.add_argument("--datasets", nargs="+", default=list(DATASETS), help=f"default: %(default)s; also {', '.join(GENERATED)}")
    p.add_argument("--profile", default="default")
    p.add_argument("--reuse-maps", action="store_true", help="use the maps built by the last run (from the cache)")
    p.add_argument(
        "--latency",
        nargs="*",
        default=None,
        help=f"also time these datasets' maps against a plain SIFT (hierloc-bench latency; default: {' '.join(LATENCY)} where "
        "evaluated; none given: no latency section)",
    )
    p.set_defaults(func=cmd_results)


def _cache() -> Path:
    root = os.environ.get("HIERLOC_CACHE") or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "hierloc"
    return Path(root).expanduser() / "results"


def _data(data) -> Path:
    if data:
        return Path(data)
    if os.environ.get("HIERLOC_DATA"):
        return Path(os.environ["HIERLOC_DATA"])
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def ordering_notes(report: dict) -> list[str]:
    """Where the measured recall order of the paper's four methods agrees with Table 4's, pair by pair."""
    from ..eval.report import format_threshold
    from ..metrics import threshold_key

    thresholds = report["thresholds_m"]
    middle = thresholds[len(thresholds) // 2]
    key = threshold_key(middle)
    methods = report["methods"]
    ran = [m for m in PAPER_ORDER if m in methods and "skipped" not in methods[m]]
    recall = {m: methods[m]["recall"][key] for m in ran}
    titles = report["titles"]
    agree, disagree, ties = [], [], []
    for i, low in enumerate(ran):
        for high in ran[i + 1 :]:  # the paper has low < high
            pair = f"{titles[low]} < {titles[high]}"
            if recall[low] < recall[high]:
                agree.append(pair)
            elif recall[low] == recall[high]:
                ties.append(f"{titles[low]} = {titles[high]}")
            else:
                disagree.append(f"{titles[low]} > {titles[high]}")
    order = " < ".join(f"{titles[m]} {100 * recall[m]:.1f} %" for m in sorted(ran, key=lambda m: recall[m]))
    lines = [f"measured at {format_threshold(middle)}: {order}"]
    errors = {m: methods[m]["median_position_error_m"] for m in ran if methods[m]["median_position_error_m"] is not None}
    if errors:
        from ..eval.report import format_length

        lines.append(
            "median position error, best first: "
            + ", ".join(f"{titles[m]} {format_length(errors[m])}" for m in sorted(errors, key=errors.get))
        )
    lines.append(f"agrees with the paper: {', '.join(agree) or 'none'}")
    if disagree:
        lines.append(f"reversed: {', '.join(disagree)}")
    if ties:
        lines.append(f"tied: {', '.join(ties)}")
    return lines


WHY = """\
## Why the ordering differs from the paper's

The paper's numbers (Table 4: Direct+FREAK 20.1 %, MNV+FREAK 13.9 %, MNV+SIFT 38.5 %,
Perfect+SIFT 39.3 % at 0.1 m) come from one large, hard dataset (its own robot sequences, 1,400
keyframes, 455k points, seasonal and lighting change). Four of the shared datasets here are small
(12-26 keyframes, 2-7k points) with queries taken between the map's views under the same light;
kitti07 (80 keyframes) and tum_rpy (358) are larger, and `synthetic_long` (`hierloc-bench synthetic`:
1,000 keyframes 7.5 cm apart along two laps of a corridor, queries from a second pass under other
light) reaches the paper's scale of keyframes. That changes what separates the methods:

- **On the small maps the prior is nearly the whole map.** N = 10 of 12-26 keyframes: retrieval (MNV), the oracle
  (Perfect) and every keyframe (Direct+SIFT) give almost the same places, so MNV+SIFT, Perfect+SIFT
  and Direct+SIFT land within a query or two of each other. The paper's gap between retrieval and
  the oracle (38.5 vs 39.3 %) is as small, for a different reason (good retrieval); the gap
  between MNV and *direct* matching, which on a large map comes from ambiguity among 455k points,
  cannot show on 5k points. On a densely recorded map the opposite shows: the 10 nearest keyframes
  are near-duplicates a few centimetres apart, so the prior covers less of the scene than the
  query sees, and matching the whole map can win (read kitti07, tum_rpy and synthetic_long for it).
- **Recall saturates.** Where every method localizes every query within the middle threshold,
  the ordering there is all ties; the median errors and the tightest threshold still separate
  the methods, and that is where to read them.
- **FREAK vs SIFT is the real difference here.** FREAK is less distinctive than SIFT: it shows as
  fewer inliers per query (the "inlier matches" row) and larger median errors for both FREAK
  methods, and at the tightest thresholds as lower recall. The paper's FREAK numbers also
  reflect maplab's learned projection and multi-index, which we do not have (see
  `runtime/eval/direct_freak.py`).
- **Direct+FREAK vs MNV+FREAK.** The paper has Direct+FREAK above MNV+FREAK: direct matching sees
  every point, the prior restricts FREAK to the retrieved places. On these small maps the prior
  restricts little, and the covisibility filter of Direct+FREAK and the place loop of MNV+FREAK
  select about the same points, so the two are close, and their order can flip by a query.
- **tum_rpy_split's queries disagree with its map's frame.** The map comes from the sequence's first half and the
  queries from its second; every method, the oracle's prior and the pycolmap reference included, is off along
  about the same direction by 1.3-2.5 cm (the row "errors' common offset": the per-axis median of the errors;
  0.1-0.3 cm on the other datasets but kitti_b's 0.7-0.9 cm). Taken off, the 5 cm cells rise by 1.7-19 points. That
  vector is fitted on the queries it is judged on, so it is a diagnostic, never a result; but it says that a
  query or two at 5 cm there is the map's frame against the ground truth (its first half's poses, or the points
  triangulated from them over the ~0.2 m the camera translates), not the localizer's.
- **Templering is an object** (~10 cm): its thresholds are 2 / 5 / 10 mm, not the paper's metres.
- Few queries (4-25 per dataset): one query is 4-25 percentage points, so orders within a few
  points are ties in all but name.
"""


def results_page(reports: dict, out_dir: Path, latency: dict | None = None) -> str:
    from ..eval.report import format_threshold, markdown_table

    any_report = next(iter(reports.values()))
    machine = any_report["machine"]
    lines = [
        "# Results: the paper's baselines and hierloc on the shared datasets",
        "",
        f"Regenerate this page and its plots with `{COMMAND}` (from the repository root, with the",
        "`[plot]` extra installed and `../shared/data` beside the repository; on this 2-core x86 the seven default",
        "datasets and the three latency runs took 5 min 22 s (2026-12-24), a loaded machine several times that;",
        "`--datasets ... synthetic_long` adds the long synthetic sequence, rendered into the cache the first time).",
        "Each dataset: map built from the known poses (`hierloc map build` settings, default profile),",
        "then `hierloc evaluate --methods all` on every query with ground truth, the methods interleaved",
        "frame by frame so that they share the machine's load. Recall: share of all queries localized within",
        "the position threshold (the paper's metric); precision: share of the localized ones.",
        "",
        f"- generated: {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}",
        f"- machine: {machine.get('cpu')}, {machine.get('logical_cores')} logical cores, {machine.get('memory_gib')} GiB, "
        f"{machine.get('platform')}; Python {machine.get('python')}, numpy {machine.get('numpy')}, "
        f"OpenCV {machine.get('opencv')}, ONNX Runtime {machine.get('onnxruntime')}",
        "- the machine may be shared (other jobs beside this one): the load averages per dataset are below;",
        "  compare times within a table (same run), not across tables",
        "",
    ]
    for name, report in reports.items():
        thresholds = ", ".join(format_threshold(t) for t in report["thresholds_m"])
        load = report.get("load_average") or {}
        m = report["map"]
        lines += [
            f"## {name}",
            "",
            f"Map: {m.get('keyframes')} keyframes, {m.get('points')} points (built in {m.get('build_s')} s); "
            f"{report['queries']} queries; thresholds {thresholds}; load average (1 min) "
            f"{(load.get('start') or ['?'])[0]} at the start, {(load.get('end') or ['?'])[0]} at the end.",
            "",
            markdown_table(report),
            "Ordering against the paper's Table 4 (MNV+FREAK < Direct+FREAK < MNV+SIFT < Perfect+SIFT):",
            "",
            *[f"- {line}" for line in ordering_notes(report)],
            "",
        ]
        for plot in ("cdf", "topview"):
            if (out_dir / "results" / name / f"{plot}.png").is_file():
                lines += [f"![{name} {plot}](results/{name}/{plot}.png)", ""]
    from .latency import latency_markdown

    lines += latency_markdown(latency or {})
    lines.append(WHY)
    return "\n".join(lines)


def dataset_root(data: Path, name: str) -> Path:
    """The folder of dataset ``name``: generated into the cache for the synthetic ones, else under ``data``."""
    if name in GENERATED:
        from .sequence import long_sequence

        root, seconds, generated = long_sequence()
        if generated:
            log.info("results: %s generated in %.0f s", name, seconds)
        return root
    root = data / name
    if not root.is_dir():
        raise ValueError(f"{root}: dataset not found (give --data, or set HIERLOC_DATA)")
    return root


def cmd_results(args) -> int:
    from ..atomic import write_text_atomic
    from .baselines import baselines_report
    from .latency import latency_report
    from .options import refuse_ignored

    refuse_ignored(args, "results")
    out_dir = Path(args.out)
    data = _data(args.data)
    timed = [n for n in LATENCY if n in args.datasets] if args.latency is None else list(args.latency)
    if set(timed) - set(args.datasets):
        raise ValueError(f"--latency {' '.join(sorted(set(timed) - set(args.datasets)))}: not among --datasets (it times their maps)")
    reports, latency = {}, {}
    for name in args.datasets:
        root = dataset_root(data, name)
        cache = _cache() / name
        map_dir = cache / "map"
        reuse = args.reuse_maps and (map_dir / "manifest.json").is_file()
        log.info("results: %s (%s)", name, "cached map" if reuse else "building the map")
        if cache.exists() and not reuse:
            shutil.rmtree(cache)
        report = baselines_report(
            root, str(map_dir) if reuse else None, args.profile, ("all",), save_map=None if reuse else map_dir, work=cache / "evaluate"
        )
        plots = out_dir / "results" / name
        plots.mkdir(parents=True, exist_ok=True)
        for key, path in report.get("plots", {}).items():
            shutil.copyfile(path, plots / f"{key}.png")
        reports[name] = report
        if name in timed:
            log.info("results: %s against a plain SIFT", name)
            latency[name] = latency_report(root, str(map_dir), args.profile, progress=False)
    write_text_atomic(out_dir / "RESULTS.md", results_page(reports, out_dir, latency))
    print(f"wrote {out_dir / 'RESULTS.md'}")
    return 0
