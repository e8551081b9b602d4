"""The evaluation's figures (the paper's Figure 6), with matplotlib (the optional extra ``[plot]``).

* ``cdf.png``: the cumulative distribution of position errors of every method on one axis
  (share of all queries within an error; a failed query never counts);
* ``topview.png``: the map's points and keyframe centres from above (the two world axes the
  keyframe centres spread over most), the queries of one method at their ground-truth position,
  coloured by position error, failures as red crosses.

Without matplotlib :func:`plots_available` says how to get it and nothing is drawn.

:func:`poses_view`: report.html's 3D view (plotly, the same extra): the map and every method's
poses, coloured by position error (:mod:`hierloc.tools.view`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

INSTALL_HINT = 'plots need matplotlib: pip install "hierloc[plot]" (or pip install matplotlib)'


def plots_available() -> tuple[bool, str]:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False, INSTALL_HINT
    return True, ""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    import io

    from ..atomic import write_bytes_atomic

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=80)
    write_bytes_atomic(path, buffer.getvalue())
    return path


def plot_cdf(errors_by_method: dict, num_queries: dict, path, thresholds=(), title: str = "") -> Path:
    """``errors_by_method``: ``{label: position errors (m) of the localized queries}``."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    finite = [e for errors in errors_by_method.values() for e in errors if e > 0]
    if finite:
        low = max(min(finite) * 0.8, 1e-5)
        high = max(max(finite) * 1.2, low * 10)
    else:
        low, high = 1e-4, 1.0
    for label, errors in errors_by_method.items():
        errors = np.sort(np.asarray(errors, dtype=np.float64))
        total = max(int(num_queries.get(label, len(errors))), 1)
        x = np.concatenate([[low], np.maximum(errors, low), [high]])
        y = np.concatenate([[0.0], np.arange(1, len(errors) + 1) / total, [len(errors) / total]])
        ax.step(x, 100 * y, where="post", label=f"{label} ({len(errors)}/{total})")
    for t in thresholds:
        ax.axvline(t, color="0.8", lw=0.8, zorder=0)
    ax.set_xscale("log")
    ax.set_xlim(low, high)
    ax.set_ylim(0, 100)
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("queries within (%)")
    ax.set_title(title or "position error, cumulative")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    try:
        return _save(fig, Path(path))
    finally:
        plt.close(fig)


def plot_topview(map, queries: list[dict], path, threshold_m: float | None = None, title: str = "") -> Path:
    """``queries``: ``[{"position": xyz of the ground truth, "error_m": float or None}]``."""
    plt = _pyplot()
    centres = np.asarray(map.keyframe_world_from_camera)[:, :3, 3]
    points = np.asarray(map.points_xyz)
    # The two axes the keyframes spread over most are the "ground plane" whatever the world's up.
    spread = np.ptp(centres, axis=0) if len(centres) > 1 else np.ones(3)
    a, b = sorted(np.argsort(spread)[-2:])
    fig, ax = plt.subplots(figsize=(6, 5))
    if len(points):
        # Keep the view on the map: points beyond the 1st-99th percentile box of the points are
        # triangulation outliers that would shrink everything else to a dot.
        lo, hi = np.percentile(points[:, [a, b]], [1, 99], axis=0)
        inside = np.all((points[:, [a, b]] >= lo) & (points[:, [a, b]] <= hi), axis=1)
        shown = points[inside]
        if len(shown) > 20000:
            shown = shown[np.random.default_rng(0).choice(len(shown), 20000, replace=False)]
        ax.scatter(shown[:, a], shown[:, b], s=0.5, c="0.75", label="map points", rasterized=True)
    ax.scatter(centres[:, a], centres[:, b], s=18, marker="^", c="tab:blue", label="keyframes")
    located = [q for q in queries if q["error_m"] is not None]
    failed = [q for q in queries if q["error_m"] is None]
    if located:
        xy = np.array([q["position"] for q in located])
        errors = np.array([max(q["error_m"], 1e-6) for q in located])
        from matplotlib.colors import LogNorm

        norm = LogNorm(vmin=errors.min(), vmax=max(errors.max(), errors.min() * 10))
        sc = ax.scatter(
            xy[:, a], xy[:, b], s=30, c=errors, cmap="viridis_r", norm=norm, edgecolors="k", linewidths=0.4, label="queries (ground truth)"
        )
        bar = fig.colorbar(sc, ax=ax)
        bar.set_label("position error (m)")
        if threshold_m:
            bar.ax.axhline(threshold_m, color="r", lw=1)
    if failed:
        xy = np.array([q["position"] for q in failed])
        ax.scatter(xy[:, a], xy[:, b], s=40, marker="x", c="tab:red", label=f"not localized ({len(failed)})")
    names = "xyz"
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or "top view")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    try:
        return _save(fig, Path(path))
    finally:
        plt.close(fig)


def poses_view(map, records: dict, titles: dict) -> tuple[str, str]:
    """(report.html's 3D view as an HTML ``<div>`` with plotly.js inlined, "") or ("", why not)."""
    from ..tools.view import figure_html, map_figure, plotly_problem

    problem = plotly_problem()
    if problem:
        return "", problem
    sets = {titles.get(m, m): list(by_name.values()) for m, by_name in records.items() if by_name}
    return figure_html(map_figure(map, sets, title="the map and every method's poses"), full_html=False), ""
