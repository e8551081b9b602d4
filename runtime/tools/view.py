"""The map view (``hierloc map view``): one self-contained HTML file with plotly (the optional extra
``[plot]``), offline; nothing on the per-frame path imports it.

What it shows, as plotly traces in this order (:func:`map_figure`):

* ``points``: the map's 3D points, at most ``max_points`` of them (an even random subsample, seeded,
  so two views of one map agree), coloured by track length (keyframes that see the point) or by
  height (along the keyframes' mean up direction: cameras have y down);
* ``keyframes``: each keyframe as a camera frustum (its centre joined to its image corners at a depth
  a fraction of the keyframe spread), hover: its name;
* per pose-record file (the schema-1 jsonl of ``serve``, ``replay``, ``evaluate``): its localized
  poses as a trajectory, coloured by position error where the truth is known (the record's own
  ``truth``/``position_error_m``, or ``--truth queries_gt.txt``), hover: name, errors, inliers, path,
  tracking state; then, when some frames were not localized but their truth is known, those frames
  at their true position as crosses;
* ``truth``: the true trajectory, when any record has a truth.

The JavaScript is plotly.js inlined (``include_plotlyjs=True``): the file loads nothing at view time.
Arrays go in as float32, which plotly writes base64-encoded: a 40k-point map stays a few MB.
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path

import numpy as np

from ..geometry import pose_error
from ..log import get_logger

log = get_logger("view")

INSTALL_HINT = 'the map view needs plotly: pip install "hierloc[plot]" (or pip install plotly)'
DEFAULT_MAX_POINTS = 50_000
COLOR_BY = ("track-length", "height")
#: The plotly element id, so a test (or a person) finds the figure: ``document.getElementById(PLOT_ID).data``.
PLOT_ID = "hierloc-view"


def plotly_problem() -> str:
    """Why the view cannot be drawn ("" when it can)."""
    try:
        import plotly  # noqa: F401
    except ImportError:
        return INSTALL_HINT
    return ""


def _go():
    problem = plotly_problem()
    if problem:
        raise ValueError(problem)
    import plotly.graph_objects as go

    return go


# --- inputs --------------------------------------------------------------------------------------
def read_pose_records(path: str | os.PathLike) -> list[dict]:
    """Every schema-1 record of a jsonl file, in file order (read only: a torn last line, what a
    service still writing may show, is skipped with a warning; any other bad line is refused)."""
    from ..formats.inputs import numbered_lines, record_problem

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--poses {path}: not found")
    records, lines = [], list(numbered_lines(path, "pose record file"))
    for index, (number, line) in enumerate(lines):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            if index == len(lines) - 1:
                log.warning(f"{path}:{number}: a torn last line (a writer still running?): skipped")
                continue
            raise ValueError(f"{path}:{number}: not a JSON line ({error})") from None
        problem = record_problem(record)
        if problem:
            raise ValueError(f"{path}:{number}: not a hierloc pose record ({problem})")
        records.append(record)
    return records


def add_truth(records: list[dict], truth: dict[str, np.ndarray]) -> list[dict]:
    """Records with ``truth`` and their errors from ``{name: world_from_camera}`` (queries_gt.txt),
    where the record does not carry them already."""
    out = []
    for record in records:
        record = dict(record)
        known = truth.get(record["name"])
        if record.get("truth") is None and known is not None:
            record["truth"] = known.tolist()
            if record["success"]:
                record["position_error_m"], record["rotation_error_deg"] = pose_error(np.asarray(record["world_from_camera"]), known)
        out.append(record)
    return out


# --- geometry ------------------------------------------------------------------------------------
def subsample(count: int, cap: int, seed: int = 0) -> np.ndarray:
    """Indices of at most ``cap`` of ``count`` items, sorted, the same on every call."""
    if count <= cap:
        return np.arange(count)
    return np.sort(np.random.default_rng(seed).choice(count, size=cap, replace=False))


def up_direction(world_from_camera: np.ndarray) -> np.ndarray:
    """The world's up as the keyframes see it: the mean of their -y axes (camera y is down)."""
    up = -world_from_camera[:, :3, 1].sum(axis=0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


def frustum_lines(world_from_camera: np.ndarray, cameras: list, depth: float) -> np.ndarray:
    """(K*16, 3) polyline vertices, NaN-separated (plotly breaks a line at a gap): per keyframe the
    centre and the image rectangle at ``depth``, then the three other rays from the centre."""
    out = np.full((len(world_from_camera), 16, 3), np.nan)
    for k, (T, camera) in enumerate(zip(world_from_camera, cameras)):
        w, h = camera.width, camera.height
        rays = np.linalg.solve(camera.K, np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64).T).T
        c, (c0, c1, c2, c3) = T[:3, 3], rays * depth @ T[:3, :3].T + T[:3, 3]
        out[k, :6] = [c, c0, c1, c2, c3, c0]
        out[k, 7:9], out[k, 10:12], out[k, 13:15] = [c, c1], [c, c2], [c, c3]
    return out.reshape(-1, 3)


def frustum_depth(centres: np.ndarray) -> float:
    """A frustum depth that reads at the map's scale: 1/20 of the keyframes' spread, else 1/10 of
    the median step between consecutive keyframes when that is larger (a dense sequence)."""
    if len(centres) < 2:
        return 1.0
    spread = float(np.linalg.norm(np.ptp(centres, axis=0)))
    step = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
    return max(spread / 20.0, step / 10.0, 1e-3)


# --- the figure ----------------------------------------------------------------------------------
def _hover(record: dict) -> str:
    def number(key, unit, digits):
        value = record.get(key)
        return "n/a" if value is None else f"{value:.{digits}f} {unit}"

    lines = [
        f"<b>{html.escape(str(record['name']))}</b> (frame {record['frame']})",
        f"position error {number('position_error_m', 'm', 3)}, rotation {number('rotation_error_deg', 'deg', 2)}",
        f"inliers {record.get('inliers', 0)}, path {html.escape(str(record.get('path') or 'n/a'))}",
        f"tracking {html.escape(str(record.get('tracking_state') or 'n/a'))}, prior {html.escape(str(record.get('prior_used') or 'n/a'))}",
    ]
    if not record["success"]:
        lines.append(f"not localized: {html.escape(str(record.get('reason', '')))}")
    return "<br>".join(lines)


def _f32(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float32)


def _coordinates(xyz: np.ndarray, origin: np.ndarray) -> dict:
    """x, y, z for plotly as float32 (base64 in the file) relative to ``origin``: a map in UTM
    coordinates keeps its centimetres (float32 of 5e6 m would keep half metres)."""
    relative = np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - origin
    return {"x": _f32(relative[:, 0]), "y": _f32(relative[:, 1]), "z": _f32(relative[:, 2])}


def _map_traces(go, map, max_points: int, color_by: str, origin: np.ndarray) -> list:
    xyz = np.asarray(map.arrays["points_xyz"])
    keep = subsample(len(xyz), max_points)
    poses = np.asarray(map.arrays["keyframe_world_from_camera"])
    if color_by == "height":
        values, title = xyz[keep] @ up_direction(poses), "height"
    else:
        values, title = map.track_lengths()[keep], "track length"
    if not len(values):
        low, high = 0.0, 1.0
    elif color_by == "height":
        low, high = np.percentile(values, [2, 98])
    else:  # a track has two keyframes at least; the longest few would wash the rest out
        low, high = 2, max(3.0, float(np.percentile(values, 98)))
    points = go.Scatter3d(
        name=f"points ({len(keep):,} of {len(xyz):,})",
        **_coordinates(xyz[keep], origin),
        mode="markers",
        marker=dict(
            size=1.5,
            color=_f32(values),
            colorscale="Viridis",
            cmin=float(low),
            cmax=float(high),
            colorbar=dict(title=title, x=1.0, len=0.45, y=0.75),
        ),
        hoverinfo="skip",
    )
    cameras = [map.keyframe_camera_model(k) for k in range(map.num_keyframes)]
    lines = frustum_lines(poses, cameras, frustum_depth(poses[:, :3, 3]))
    names = np.repeat(np.asarray(map.keyframe_names, dtype=object), 16)
    keyframes = go.Scatter3d(
        name=f"keyframes ({map.num_keyframes})",
        **_coordinates(lines, origin),
        mode="lines",
        line=dict(color="rgba(60,60,200,0.6)", width=2),
        text=names.tolist(),
        hovertemplate="keyframe %{text}<extra></extra>",
    )
    return [points, keyframes]


def _pose_traces(go, label: str, records: list[dict], error_range: tuple[float, float], first: bool, origin: np.ndarray) -> list:
    localized = [r for r in records if r["success"]]
    xyz = np.array([np.asarray(r["world_from_camera"])[:3, 3] for r in localized]).reshape(-1, 3)
    errors = [r.get("position_error_m") for r in localized]
    has_error = any(e is not None for e in errors)
    marker = dict(size=4)
    if has_error:  # unknown errors (no truth for that frame) in grey, via NaN outside the scale
        marker.update(
            color=_f32([np.nan if e is None else e for e in errors]),
            colorscale="RdYlGn_r",
            cmin=error_range[0],
            cmax=error_range[1],
            showscale=first,
            colorbar=dict(title="position error (m)", x=1.0, len=0.45, y=0.25),
        )
    traces = [
        go.Scatter3d(
            name=f"{label}: {len(localized)} of {len(records)} localized",
            **_coordinates(xyz, origin),
            mode="lines+markers",
            line=dict(color="rgba(40,40,40,0.5)", width=2),
            marker=marker,
            text=[_hover(r) for r in localized],
            hovertemplate="%{text}<extra>" + label + "</extra>",
        )
    ]
    missed = [r for r in records if not r["success"] and r.get("truth") is not None]
    if missed:
        at = np.array([np.asarray(r["truth"])[:3, 3] for r in missed])
        traces.append(
            go.Scatter3d(
                name=f"{label}: {len(missed)} not localized (at their truth)",
                **_coordinates(at, origin),
                mode="markers",
                marker=dict(size=4, color="red", symbol="x"),
                text=[_hover(r) for r in missed],
                hovertemplate="%{text}<extra>" + label + "</extra>",
            )
        )
    return traces


def map_figure(
    map,
    pose_sets: dict[str, list[dict]] | None = None,
    max_points: int = DEFAULT_MAX_POINTS,
    color_by: str = "track-length",
    title: str = "",
):
    """The plotly figure: the map's points and keyframes, then each pose set's trajectory
    (``{label: records}``), then the truth (module docstring)."""
    go = _go()
    if color_by not in COLOR_BY:
        raise ValueError(f"--color-by {color_by!r}: use one of {', '.join(COLOR_BY)}")
    centres = np.asarray(map.arrays["keyframe_world_from_camera"])[:, :3, 3]
    middle = centres.mean(axis=0) if len(centres) else np.zeros(3)
    origin = np.where(np.abs(middle) > 1e3, np.round(middle), 0.0)  # far from 0 (UTM): drawn relative to it
    traces = _map_traces(go, map, max_points, color_by, origin)
    pose_sets = pose_sets or {}
    errors = [r["position_error_m"] for rs in pose_sets.values() for r in rs if r.get("position_error_m") is not None]
    error_range = (0.0, float(np.percentile(errors, 90)) if errors else 1.0)
    truths: dict[str, np.ndarray] = {}
    for index, (label, records) in enumerate(pose_sets.items()):
        traces += _pose_traces(go, label, records, error_range, first=index == 0, origin=origin)
        for r in records:
            if r.get("truth") is not None:
                truths.setdefault(r["name"], np.asarray(r["truth"])[:3, 3])
    if truths:
        at = np.array(list(truths.values()))
        traces.append(
            go.Scatter3d(
                name=f"truth ({len(at)})",
                **_coordinates(at, origin),
                mode="lines",
                line=dict(color="rgba(0,150,0,0.5)", width=3, dash="dash"),
                hoverinfo="skip",
            )
        )
    figure = go.Figure(traces)
    figure.update_layout(
        title=title,
        scene=dict(aspectmode="data", **{f"{a}axis_title": f"{a} - {o:.0f}" if o else a for a, o in zip("xyz", origin)}),
        legend=dict(x=0.0, y=1.0, bgcolor="rgba(255,255,255,0.7)"),
        margin=dict(l=0, r=0, t=40 if title else 10, b=0),
    )
    return figure


def figure_html(figure, full_html: bool = True, post_script: str | None = None, include_plotlyjs: bool = True) -> str:
    """The figure as HTML with plotly.js inlined (no network at view time). ``full_html=False``:
    a ``<div>`` (with its script) to place in a page of one's own (:mod:`hierloc.eval.report`);
    ``post_script``: JavaScript run once the figure is drawn (``hierloc-bench view`` times it)."""
    return figure.to_html(
        include_plotlyjs=include_plotlyjs,
        full_html=full_html,
        div_id=PLOT_ID if full_html else None,
        default_height="95vh" if full_html else "700px",
        post_script=post_script,
        config={"displaylogo": False},
    )


# --- the verb ------------------------------------------------------------------------------------
def write_map_view(
    map_path,
    out,
    poses=(),
    truth=None,
    max_points: int = DEFAULT_MAX_POINTS,
    color_by: str = "track-length",
    post_script: str | None = None,
) -> dict:
    """``hierloc map view``: write ``out`` (atomically); return what it shows and its size."""
    from ..atomic import write_text_atomic
    from ..formats.queries import load_queries_gt
    from ..map import Map

    problem = plotly_problem()
    if problem:
        raise ValueError(problem)  # before loading anything
    if max_points < 0:
        raise ValueError(f"--max-points {max_points}: must be >= 0")
    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"--out {out}: the view is an HTML file; name it .html")
    known = load_queries_gt(truth) if truth else {}
    pose_sets = {}
    for path in poses:
        records = add_truth(read_pose_records(path), known)
        label = Path(path).name if Path(path).name not in pose_sets else str(path)
        pose_sets[label] = records
    map = Map.load(map_path)
    figure = map_figure(
        map, pose_sets, max_points, color_by, title=f"{Path(map_path).name}: {map.num_keyframes} keyframes, {map.num_points:,} points"
    )
    html = figure_html(figure, post_script=post_script)
    write_text_atomic(out, html)
    return {
        "out": str(out),
        "bytes": out.stat().st_size,
        "points_shown": int(min(map.num_points, max_points)),
        "points": map.num_points,
        "keyframes": map.num_keyframes,
        "pose_files": {label: len(records) for label, records in pose_sets.items()},
        "traces": len(figure.data),
    }
