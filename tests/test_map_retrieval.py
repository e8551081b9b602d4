"""Issue 32: the prior's measures (place / prior recall), covisibility supervision, place ranking,
and a map's own retrieval graph (stored, checked, used; the student as the fallback)."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.eval.prior_recall import prior_recall, query_hits
from hierloc.geometry import Camera, pose_matrix
from hierloc.map import Map


def line_map(observed) -> Map:
    """Keyframes 1 m apart along x, all facing +z; ``observed[k]``: the points keyframe k sees."""
    count = len(observed)
    num_points = max(max(points) for points in observed) + 1
    obs_keyframe = [k for k, points in enumerate(observed) for _ in points]
    obs_point = [p for points in observed for p in points]
    rng = np.random.default_rng(0)
    return Map.from_observations(
        keyframe_names=[f"kf{k}.png" for k in range(count)],
        cameras=[Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))],
        keyframe_camera=np.zeros(count, np.int32),
        keyframe_world_from_camera=np.stack([pose_matrix(np.eye(3), [float(k), 0.0, 0.0]) for k in range(count)]),
        points_xyz=rng.standard_normal((num_points, 3)) + [0, 0, 5],
        points_descriptor=rng.integers(0, 256, (num_points, 128), dtype=np.uint8),
        obs_keyframe=np.array(obs_keyframe),
        obs_point=np.array(obs_point),
        obs_xy=rng.uniform(0, 320, (len(obs_point), 2)),
    )


# keyframes 0-2 see points 0-9; keyframe 3 shares 2 of its 10 points with them (20 %), 4 shares 1 (10 %)
OBSERVED = [range(10), range(10), range(10), [8, 9, *range(10, 18)], [9, *range(10, 19)], range(20, 30)]


def test_place_and_prior_recall_on_a_known_case():
    map = line_map([list(p) for p in OBSERVED])
    truth = pose_matrix(np.eye(3), [0.1, 0.0, 0.0])  # the oracle ranks 0, 1, 2, 3, ...
    assert query_hits(map, [4, 3], truth, at=(1, 2)) == {1: (False, False), 2: (True, False)}
    rankings = [[4, 3], [5, 0], [1, 5]]
    measure = prior_recall(map, rankings, [truth] * 3, at=(1, 2))
    assert measure == {
        "queries": 3,
        "place_recall": {"1": 0.3333, "2": 1.0},
        "prior_recall": {"1": 0.0, "2": 0.6667},  # keyframe 1 is not the oracle's first
    }
    # the oracle moves with the truth: at x = 4.9 its nearest are 5, 4, 3 (points 8-29), which keyframe 0
    # meets at exactly 20 % (points 8, 9) and keyframe 5 is
    far = pose_matrix(np.eye(3), [4.9, 0.0, 0.0])
    assert query_hits(map, [0, 5], far, at=(1, 2)) == {1: (True, False), 2: (True, True)}


def test_prior_recall_without_queries():
    map = line_map([list(p) for p in OBSERVED])
    assert prior_recall(map, [], [], at=(10, 50)) == {
        "queries": 0,
        "place_recall": {"10": None, "50": None},
        "prior_recall": {"10": None, "50": None},
    }
    with pytest.raises(ValueError, match="2 rankings for 1"):
        prior_recall(map, [[0], [1]], [np.eye(4)])
