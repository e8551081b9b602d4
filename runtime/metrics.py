"""Localization metrics, as the paper defines them, and the replay report.

* recall at a threshold: share of **all** queries localized with a position error within it
  (the paper's); ``recall_pose``: within a position and a rotation threshold both;
* precision at a threshold: share of **localized** queries within it;
* median position / rotation errors over the localized queries;
* timing: p50 / p95 per profiler stage over all queries (failed ones cost time too);
* the errors' common offset (:func:`common_offset`): a diagnostic of the ground truth against the map.
"""

from __future__ import annotations

import numpy as np

from .profiler import STAGES, percentiles

THRESHOLDS_M = (0.01, 0.05, 0.1, 0.25, 0.5, 1.0)
#: (position m, rotation deg) pairs for recall on the full pose: position alone counts a pose
#: rotated by 180 degrees (e.g. from a negative focal length) as correct.
POSE_THRESHOLDS = ((0.01, 1.0), (0.05, 2.0), (0.1, 5.0), (0.25, 5.0), (0.5, 10.0), (1.0, 10.0))


def threshold_key(threshold_m: float) -> str:
    return f"{threshold_m}m"  # "0.01m", ..., "0.1m", "1.0m"


def accuracy(position_errors, num_queries: int, thresholds=THRESHOLDS_M) -> tuple[dict, dict]:
    """(recall, precision) keyed by :func:`threshold_key`; errors of the localized queries."""
    errors = np.asarray(position_errors, dtype=np.float64)
    recall, precision = {}, {}
    for t in thresholds:
        within = int((errors <= t).sum())
        recall[threshold_key(t)] = within / num_queries if num_queries else 0.0
        precision[threshold_key(t)] = within / len(errors) if len(errors) else 0.0
    return recall, precision


def pose_threshold_key(threshold_m: float, threshold_deg: float) -> str:
    return f"{threshold_m}m,{threshold_deg}deg"  # "0.1m,5.0deg"


def pose_recall(errors, num_queries: int, thresholds=POSE_THRESHOLDS) -> dict:
    """Share of all queries within both the position and the rotation threshold.

    ``errors``: (position_m, rotation_deg) of the localized queries."""
    pairs = np.asarray(errors, dtype=np.float64).reshape(-1, 2)
    return {
        pose_threshold_key(t, r): (int(((pairs[:, 0] <= t) & (pairs[:, 1] <= r)).sum()) / num_queries if num_queries else 0.0)
        for t, r in thresholds
    }


#: fewer localized queries with ground truth: no common offset (a median of one or two is the errors themselves)
MIN_OFFSET_QUERIES = 5


def common_offset(records: list[dict], thresholds=THRESHOLDS_M) -> dict | None:
    """The position error every localized query shares: the per-axis median of its camera centre minus the
    truth's (map units), ``vector_m`` and ``length_m``, and ``recall`` (share of all queries, as
    :func:`accuracy`) with that vector taken off every localized query's error. None under
    :data:`MIN_OFFSET_QUERIES` localized queries with their truth.

    A diagnostic, not a result: the vector is fitted on the queries it is judged on. It tells a map whose
    frame and the queries' ground truth disagree (the known poses it was built from, or the points
    triangulated from them), which no localizer can see. On tum_rpy_split (map from the sequence's first
    half, queries from its second) every method, the oracle's prior and the pycolmap reference included,
    is 1.3-2.5 cm off along about the same direction, against 0.1-0.2 cm on tum_rpy (map and queries
    interleaved), so its 5 cm cells measure that offset too (docs/DECISIONS.md, issue 32)."""
    pairs = [
        (np.asarray(r["world_from_camera"], np.float64)[:3, 3], np.asarray(r["truth"], np.float64)[:3, 3])
        for r in records
        if r.get("success") and r.get("truth") is not None and r.get("world_from_camera") is not None
    ]
    if len(pairs) < MIN_OFFSET_QUERIES:
        return None
    errors = np.array([estimate - truth for estimate, truth in pairs])
    vector = np.median(errors, axis=0)
    recall, _ = accuracy(np.linalg.norm(errors - vector, axis=1), len(records), thresholds)
    return {"vector_m": [float(v) for v in vector], "length_m": float(np.linalg.norm(vector)), "recall": recall}


def timing_summary(timings: list[dict]) -> dict:
    """``{stage: {"p50": ms, "p95": ms}}`` over the given per-query timing dicts."""
    return {stage: percentiles([t.get(stage, 0.0) for t in timings], empty=0.0) for stage in STAGES}


def build_report(records: list[dict], with_ground_truth: bool) -> dict:
    """The replay report from the per-query JSON records (see :mod:`hierloc.stream.replay`).

    Keys: ``queries``, ``localized``, ``recall``, ``recall_pose``, ``precision``, ``median_position_error_m``,
    ``median_rotation_error_deg``, ``common_offset``, ``timing_ms``; the accuracy keys only with ground truth.
    """
    localized = [r for r in records if r.get("success")]
    report: dict = {"queries": len(records), "localized": len(localized)}
    if with_ground_truth:
        position = [r["position_error_m"] for r in localized if r.get("position_error_m") is not None]
        rotation = [r["rotation_error_deg"] for r in localized if r.get("rotation_error_deg") is not None]
        recall, precision = accuracy(position, len(records))
        report["recall"] = recall
        report["precision"] = precision
        pairs = [
            (r["position_error_m"], r["rotation_error_deg"])
            for r in localized
            if r.get("position_error_m") is not None and r.get("rotation_error_deg") is not None
        ]
        report["recall_pose"] = pose_recall(pairs, len(records))
        report["median_position_error_m"] = float(np.median(position)) if position else None
        report["median_rotation_error_deg"] = float(np.median(rotation)) if rotation else None
        report["common_offset"] = common_offset(records)
    report["timing_ms"] = timing_summary([r.get("timings_ms", {}) for r in records])
    return report
