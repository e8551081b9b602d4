"""The errors' common offset (hierloc.metrics.common_offset): exact values on a known case, the recall
without it, what it ignores, too few queries, and its place in both reports."""

import numpy as np
import pytest

from hierloc.eval.report import markdown_table, summarize
from hierloc.metrics import MIN_OFFSET_QUERIES, build_report, common_offset


def _posed(name, error_xyz, success=True):
    truth = np.eye(4)
    truth[:3, 3] = [1.0, 2.0, 3.0]
    estimate = truth.copy()
    estimate[:3, 3] += error_xyz
    return {
        "name": name,
        "success": success,
        "world_from_camera": estimate.tolist() if success else None,
        "truth": truth.tolist(),
        "position_error_m": float(np.linalg.norm(error_xyz)) if success else None,
        "rotation_error_deg": 0.0 if success else None,
        "inliers": 100,
        "places_found": 1,
        "places_tried": 1,
        "timings_ms": {"total": 10.0},
    }


def _shifted():
    """Six queries 2 cm off along x, each with its own small error; one more not localized."""
    own = [(0.001, 0, 0), (-0.001, 0, 0), (0, 0.002, 0), (0, -0.002, 0), (0, 0, 0.003), (0, 0, -0.003)]
    records = [_posed(f"q{i}", np.array([0.02, 0.0, 0.0]) + e) for i, e in enumerate(own)]
    return records + [_posed("lost", np.zeros(3), success=False)]


def test_offset_is_the_median_error_and_recall_counts_every_query():
    offset = common_offset(_shifted(), thresholds=(0.01, 0.05))
    np.testing.assert_allclose(offset["vector_m"], [0.02, 0.0, 0.0], atol=1e-12)
    assert offset["length_m"] == pytest.approx(0.02)
    # without the offset every localized query is within 3 mm: 6 of the 7 queries, the lost one counted
    assert offset["recall"] == {"0.01m": pytest.approx(6 / 7), "0.05m": pytest.approx(6 / 7)}
    raw = build_report(_shifted(), with_ground_truth=True)
    assert raw["recall"]["0.01m"] == 0.0  # with it, none within 1 cm
    assert raw["common_offset"]["vector_m"] == pytest.approx([0.02, 0.0, 0.0], abs=1e-12)


def test_a_far_outlier_does_not_move_the_median():
    records = _shifted() + [_posed("far", np.array([5.0, -3.0, 2.0]))]
    np.testing.assert_allclose(common_offset(records)["vector_m"], [0.02, 0.0, 0.0], atol=0.0015)


def test_too_few_or_no_truth_gives_none():
    assert common_offset([]) is None
    few = _shifted()[: MIN_OFFSET_QUERIES - 1]
    assert common_offset(few) is None
    no_truth = [dict(r, truth=None) for r in _shifted()]
    assert common_offset(no_truth) is None


def test_evaluate_table_shows_the_offset_row():
    row = summarize(_shifted(), (0.01, 0.05))
    assert row["common_offset"]["length_m"] == pytest.approx(0.02)
    table = markdown_table({"methods": {"mnv_sift": row}, "thresholds_m": [0.01, 0.05]})
    assert "| errors' common offset; recall without it (a diagnostic) | 2.0 cm; 85.7 / 85.7 % |" in table
    bare = summarize([_posed("a", np.zeros(3))], (0.01,))
    assert bare["common_offset"] is None
    assert "common offset" not in markdown_table({"methods": {"mnv_sift": bare}, "thresholds_m": [0.01]})
