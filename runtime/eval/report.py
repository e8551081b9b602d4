"""The evaluation report: one summary per method from its per-query records, and its Markdown table.

Per method (``report.json`` ``"methods": {id: ...}``; threshold keys as replay's report, e.g.
``"0.1m"``, from :func:`hierloc.metrics.threshold_key`):

* ``queries``, ``localized``;
* ``recall`` (share of all queries within the threshold) and ``precision`` (share of the
  localized ones), :func:`hierloc.metrics.accuracy`;
* ``median_position_error_m``, ``median_rotation_error_deg`` over the localized queries;
* ``common_offset``: the errors' common vector and the recall without it (:func:`hierloc.metrics.common_offset`,
  a diagnostic of the ground truth against the map);
* the paper's Table 2 statistics: ``inlier_matches`` (mean inliers of the localized queries),
  ``places_retrieved`` (mean places found per query that formed places: not one the re-rank's pose stood
  for), ``places_evaluated_until_success`` (mean places tried by the localized queries);
* ``place_points_p50``: the median over queries of the points matched (the places tried, summed;
  issue 18), and ``first_place_points_p50``: the median size of the first place tried;
* ``timing_ms``: p50 / p95 per profiler stage over all queries (failed ones cost time too);
  ``total_ms_p50``.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import numpy as np

from ..metrics import accuracy, common_offset, threshold_key, timing_summary
from ..profiler import STAGES


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _median(values) -> float | None:
    return float(np.median(values)) if len(values) else None


def summarize(records: list[dict], thresholds) -> dict:
    """The summary of one method (see the module doc) from its poses.jsonl records."""
    localized = [r for r in records if r.get("success")]
    position = [r["position_error_m"] for r in localized if r.get("position_error_m") is not None]
    rotation = [r["rotation_error_deg"] for r in localized if r.get("rotation_error_deg") is not None]
    recall, precision = accuracy(position, len(records), thresholds)
    timing = timing_summary([r.get("timings_ms", {}) for r in records])
    return {
        "queries": len(records),
        "localized": len(localized),
        "recall": recall,
        "precision": precision,
        "median_position_error_m": _median(position),
        "median_rotation_error_deg": _median(rotation),
        "common_offset": common_offset(records, thresholds),
        "inlier_matches": _mean([r["inliers"] for r in localized]),
        # of the frames that reached the localizer and formed places (one the re-rank's pose stood for formed none)
        "places_retrieved": _mean([r["places_found"] for r in records if "places_found" in r and r.get("path") != "rerank"]),
        "places_evaluated_until_success": _mean([r["places_tried"] for r in localized]),
        # the localized frames whose pose was the re-rank's (localizer.rerank_pose_min_inliers): no place was evaluated
        "posed_by_rerank": _mean([float(r.get("path") == "rerank") for r in localized]),
        "place_points_p50": _median([sum(r["place_points"]) for r in records if r.get("place_points")]),
        "first_place_points_p50": _median([r["place_points"][0] for r in records if r.get("place_points")]),
        "timing_ms": timing,
        "total_ms_p50": timing["total"]["p50"],
    }


# --- Markdown ------------------------------------------------------------------------------------
def format_threshold(threshold_m: float) -> str:
    if threshold_m < 0.01:
        return f"{threshold_m * 1000:g} mm"
    if threshold_m < 1.0:
        return f"{threshold_m * 100:g} cm"
    return f"{threshold_m:g} m"


def format_length(metres) -> str:
    if metres is None:
        return "-"
    if metres < 0.01:
        return f"{metres * 1000:.2f} mm"
    if metres < 1.0:
        return f"{metres * 100:.1f} cm"
    return f"{metres:.2f} m"


def _number(value, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _share(value) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def _prior_rows(row, ran_rows) -> None:
    """Place and prior recall (issue 32): of the prior frames used, and of the source's ranking."""
    if not any("prior_recall" in r for r in ran_rows):
        return

    def cell(r, kind, which):
        measure = r.get("prior_recall", {}).get(which)
        if not measure:
            return "-"
        return ", ".join(f"{v:.2f} @{n}" if v is not None else f"- @{n}" for n, v in measure[kind].items())

    row("prior source", lambda r, m: r.get("prior_recall", {}).get("source", "-"))
    for kind, label in (("place_recall", "place recall"), ("prior_recall", "prior recall")):
        row(f"{label}, prior frames used", lambda r, m, k=kind: cell(r, k, "used"))
        row(f"{label}, source's ranking", lambda r, m, k=kind: cell(r, k, "ranking"))


def _offset_cell(offset: dict | None, thresholds) -> str:
    """``1.6 cm; 90.8 / 100.0 / 100.0 %``: the common offset's length, then the recall at each threshold without it."""
    if not offset:
        return "-"
    recall = " / ".join(f"{100 * offset['recall'][threshold_key(t)]:.1f}" for t in thresholds)
    return f"{format_length(offset['length_m'])}; {recall} %"


def markdown_table(report: dict) -> str:
    """The methods as columns, one row per statistic; skipped methods say why under the table."""
    methods = report["methods"]
    ran = [m for m, row in methods.items() if "skipped" not in row]
    thresholds = report["thresholds_m"]
    titles = report.get("titles", {})
    lines = []
    if ran:
        lines.append("| | " + " | ".join(titles.get(m, m) for m in ran) + " |")
        lines.append("|---|" + "---|" * len(ran))

        def row(label, cell):
            lines.append(f"| {label} | " + " | ".join(cell(methods[m], m) for m in ran) + " |")

        row("localized", lambda r, m: f"{r['localized']} / {r['queries']}")
        for t in thresholds:
            key = threshold_key(t)
            row(f"Recall @ {format_threshold(t)}", lambda r, m, key=key: f"{100 * r['recall'][key]:.1f} %")
        for t in thresholds:
            key = threshold_key(t)
            row(f"Precision @ {format_threshold(t)}", lambda r, m, key=key: f"{100 * r['precision'][key]:.1f} %")
        row("median position error", lambda r, m: format_length(r["median_position_error_m"]))
        row(
            "median rotation error",
            lambda r, m: "-" if r["median_rotation_error_deg"] is None else f"{r['median_rotation_error_deg']:.2f}°",
        )
        if any(methods[m].get("common_offset") for m in ran):
            row("errors' common offset; recall without it (a diagnostic)", lambda r, m: _offset_cell(r.get("common_offset"), thresholds))
        row("inlier matches (mean, localized)", lambda r, m: _number(r["inlier_matches"]))
        row("places retrieved (mean)", lambda r, m: _number(r["places_retrieved"], 2))
        row("places evaluated until success (mean)", lambda r, m: _number(r["places_evaluated_until_success"], 2))
        if any(methods[m].get("posed_by_rerank") for m in ran):
            row("posed by the re-rank, no place evaluated (localized)", lambda r, m: _share(r.get("posed_by_rerank")))
        if any(methods[m].get("place_points_p50") is not None for m in ran):
            row(
                "points matched (p50; first place)",
                lambda r, m: f"{_number(r.get('place_points_p50'), 0)}; {_number(r.get('first_place_points_p50'), 0)}",
            )
        _prior_rows(row, [methods[m] for m in ran])
        for stage in STAGES:
            if any(methods[m]["timing_ms"][stage]["p95"] > 0 for m in ran):
                row(f"{stage} p50 / p95 ms", lambda r, m, s=stage: f"{r['timing_ms'][s]['p50']:.1f} / {r['timing_ms'][s]['p95']:.1f}")
        paper = report.get("paper_recall_0_1m", {})
        if any(m in paper for m in ran):
            row("paper: Recall @ 10 cm (Table 4)", lambda r, m: f"{100 * paper[m]:.1f} %" if m in paper else "-")
    skipped = [(m, row["skipped"]) for m, row in methods.items() if "skipped" in row]
    if skipped:
        lines.append("")
        lines += [f"- `{m}` skipped: {why}" for m, why in skipped]
    return "\n".join(lines) + "\n"


def _load(report: dict, when: str) -> str:
    values = (report.get("load_average") or {}).get(when)
    return " / ".join(f"{v:.1f}" for v in values) if values else "?"


def markdown_report(report: dict, plots: dict | None = None) -> str:
    """The whole report.md: what ran where, the table, the plots."""
    machine = report.get("machine", {})
    lines = [
        f"# hierloc evaluate: {report.get('name') or report.get('map', {}).get('path', '')}",
        "",
        f"- map: `{report['map'].get('path', '')}` ({report['map'].get('keyframes')} keyframes, "
        f"{report['map'].get('points')} points); queries: {report['queries']}; profile: `{report['profile']}`",
        f"- machine: {machine.get('cpu', '?')}, {machine.get('logical_cores', '?')} logical cores, "
        f"{machine.get('memory_gib', '?')} GiB, Python {machine.get('python', '?')}; load average (1/5/15 min) "
        f"{_load(report, 'start')} at the start, {_load(report, 'end')} at the end; methods interleaved frame by frame",
        "- recall: share of all queries within the position threshold; precision: share of the localized ones",
        "",
        markdown_table(report),
    ]
    for name, path in (plots or {}).items():
        if path:
            lines += [f"![{name}]({path})", ""]
    return "\n".join(lines)


# --- report.html ---------------------------------------------------------------------------------
PAGE_STYLE = (
    "body{font-family:sans-serif;margin:1.5em;max-width:1400px}table{border-collapse:collapse}"
    "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child{text-align:left}"
    "img{max-width:48%;margin:4px}code{background:#f3f3f3}"
)


def _inline(text: str) -> str:
    """Escaped text with Markdown's `code` as <code>."""
    return re.sub(r"`([^`]*)`", r"<code>\1</code>", html.escape(text))


def _image(path: Path, name: str) -> str:
    """A PNG inlined as a data URI: the page stays one file that loads nothing."""
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<img alt="{html.escape(name)}" src="data:image/png;base64,{data}">'


def html_report(report: dict, plots: dict | None = None, view: str = "") -> str:
    """report.html: report.md's text and table, its plots (``{name: path}``, inlined) and ``view``
    (the 3D view of every method's poses, :func:`hierloc.eval.plots.poses_view`; "" for none),
    in one self-contained page."""
    body, table, items = [], [], []

    def flush():
        if items:
            body.append("<ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>")
            items.clear()
        if table:
            head, rows = table[0], [r for r in table[1:] if not set("".join(r)) <= set("-")]
            body.append(
                "<table><tr>"
                + "".join(f"<th>{_inline(c)}</th>" for c in head)
                + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows)
                + "</table>"
            )
            table.clear()

    for line in markdown_report(report).splitlines():
        if line.startswith("|"):
            table.append([cell.strip() for cell in line.strip().strip("|").split("|")])
            continue
        if line.startswith("- "):
            items.append(_inline(line[2:]))
            continue
        flush()
        if line.startswith("# "):
            body.append(f"<h1>{_inline(line[2:])}</h1>")
        elif line.strip():
            body.append(f"<p>{_inline(line)}</p>")
    flush()
    shown = [_image(path, name) for name, path in (plots or {}).items() if path and Path(path).is_file()]
    if shown:
        body.append("<h2>Plots</h2>" + "".join(shown))
    if view:
        body.append("<h2>Every method's poses in 3D</h2>" + view)
    title = html.escape(f"hierloc evaluate: {report.get('name') or ''}")
    return (
        f'<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>{title}</title><style>{PAGE_STYLE}</style></head><body>\n'
        + "\n".join(body)
        + "\n</body></html>\n"
    )
