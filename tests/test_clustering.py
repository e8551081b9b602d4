import numpy as np
import pytest

from hierloc.clustering import Clusterer, cluster_places
from hierloc.geometry import Camera
from hierloc.map import Map


def random_map(rng, num_keyframes, num_points, num_obs):
    obs_keyframe = rng.integers(0, num_keyframes, num_obs)
    obs_point = rng.integers(0, num_points, num_obs)
    # One observation per (keyframe, point) pair, as in a real map.
    pairs = np.unique(np.stack([obs_keyframe, obs_point], 1), axis=0)
    return Map.from_observations(
        [f"kf{i}" for i in range(num_keyframes)],
        [Camera.from_string("PINHOLE 64 48 50 50 32 24")],
        np.zeros(num_keyframes, np.int32),
        np.tile(np.eye(4), (num_keyframes, 1, 1)),
        rng.normal(size=(num_points, 3)),
        rng.integers(0, 256, (num_points, 128)),
        pairs[:, 0],
        pairs[:, 1],
        rng.uniform(0, 48, (len(pairs), 2)),
    )


def reference_places(map, prior_frames):
    """Plain Python: BFS over the frame-point bipartite graph; sets, then the documented order."""
    prior = list(dict.fromkeys(int(f) for f in prior_frames))
    points_of = {f: set(map.keyframe_points(f).tolist()) for f in prior}
    unvisited = set(prior)
    places = []
    for start in prior:
        if start not in unvisited:
            continue
        frames, points, queue = {start}, set(points_of[start]), [start]
        unvisited.discard(start)
        while queue:
            frame = queue.pop()
            for other in list(unvisited):
                if points_of[other] & points_of[frame]:
                    unvisited.discard(other)
                    frames.add(other)
                    points |= points_of[other]
                    queue.append(other)
        best_rank = min(prior.index(f) for f in frames)
        places.append((frames, points, best_rank))
    places.sort(key=lambda p: (-len(p[0]), -len(p[1]), p[2]))
    return [(frames, points) for frames, points, _ in places]


@pytest.mark.parametrize("seed", range(12))
def test_matches_python_reference_on_random_graphs(seed):
    rng = np.random.default_rng(seed)
    # Sparse graphs give many small places, dense ones a single big place: cover both.
    num_keyframes = int(rng.integers(5, 40))
    num_points = int(rng.integers(50, 2000))
    num_obs = int(rng.integers(10, 3 * num_points))
    map = random_map(rng, num_keyframes, num_points, num_obs)
    clusterer = Clusterer(map)
    for _ in range(5):
        n = int(rng.integers(1, num_keyframes + 1))
        prior = rng.choice(num_keyframes, n, replace=False).astype(np.int32)
        places = clusterer(prior)
        expected = reference_places(map, prior)
        assert len(places) == len(expected)
        for place, (frames, points) in zip(places, expected):
            assert set(place.prior_frames.tolist()) == frames
            assert len(place.point_indices) == len(points)
            assert set(place.point_indices.tolist()) == points
            assert place.prior_frames.dtype == np.int32 and place.point_indices.dtype == np.int32


def test_known_case_two_places_sorted():
    # kf0-kf1 share point 1; kf2 alone with 3 points; kf3 observes nothing.
    map = Map.from_observations(
        ["a", "b", "c", "d"],
        [Camera.from_string("PINHOLE 64 48 50 50 32 24")],
        np.zeros(4, np.int32),
        np.tile(np.eye(4), (4, 1, 1)),
        np.zeros((7, 3)),
        np.zeros((7, 128)),
        obs_keyframe=[0, 0, 1, 1, 2, 2, 2],
        obs_point=[0, 1, 1, 2, 3, 4, 5],
        obs_xy=np.zeros((7, 2)),
    )
    places = cluster_places(map, np.array([2, 3, 1, 0]))
    assert [sorted(p.prior_frames.tolist()) for p in places] == [[0, 1], [2], [3]]
    assert [sorted(p.point_indices.tolist()) for p in places] == [[0, 1, 2], [3, 4, 5], []]
    # Equal places keep the prior order: kf2 (rank 0) before kf0 (rank 3) when both alone.
    places = cluster_places(map, np.array([0, 2]))
    assert [p.prior_frames.tolist() for p in places] == [[2], [0]]


def test_empty_and_bad_input():
    rng = np.random.default_rng(0)
    map = random_map(rng, 5, 30, 60)
    assert cluster_places(map, np.zeros(0, np.int32)) == []
    clusterer = Clusterer(map)
    assert clusterer([]) == []
    with pytest.raises(ValueError, match="outside"):
        clusterer(np.array([5]))
    with pytest.raises(ValueError, match="integer"):
        clusterer(np.array([0.5]))


def test_duplicates_and_state_reset():
    rng = np.random.default_rng(1)
    map = random_map(rng, 10, 200, 400)
    clusterer = Clusterer(map)
    first = [(p.prior_frames.copy(), p.point_indices.copy()) for p in clusterer(np.array([3, 1, 3, 7]))]
    again = clusterer(np.array([3, 1, 7]))
    assert [sorted(f.tolist()) for f, _ in first] == [sorted(p.prior_frames.tolist()) for p in again]
    assert [sorted(q.tolist()) for _, q in first] == [sorted(p.point_indices.tolist()) for p in again]
    # The per-point table is clean after each call.
    assert (clusterer._point_owner == -1).all()
