import numpy as np
import pytest

from hierloc.geometry import Camera
from hierloc.localize.clustering import Clusterer, GrownClusterer, cluster_places, make_clusterer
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


# --- issue 18: places grown through the covisibility graph --------------------------------------
def chain_map(frame_points):
    """A map whose keyframe i observes exactly ``frame_points[i]``."""
    obs_keyframe = [f for f, points in enumerate(frame_points) for _ in points]
    obs_point = [p for points in frame_points for p in points]
    num_points = max(obs_point) + 1
    k = len(frame_points)
    return Map.from_observations(
        [f"kf{i}" for i in range(k)],
        [Camera.from_string("PINHOLE 64 48 50 50 32 24")],
        np.zeros(k, np.int32),
        np.tile(np.eye(4), (k, 1, 1)),
        np.zeros((num_points, 3)),
        np.zeros((num_points, 128)),
        obs_keyframe=obs_keyframe,
        obs_point=obs_point,
        obs_xy=np.zeros((len(obs_point), 2)),
    )


# kf0 points 0-9; kf1 shares 6 of them (4-9) and adds 10-13; kf2 shares 2 with kf0 (0, 1) and
# adds 14-21; kf3 shares 4 with kf1 (10-13) and adds 22-25; kf4 is a near-duplicate of kf0
# (0-8); kf5 is elsewhere (30-37), kf6 shares 5 with kf5 (33-37) and adds 38-39.
GRAPH = [
    list(range(0, 10)),
    list(range(4, 14)),
    [0, 1] + list(range(14, 22)),
    list(range(10, 14)) + list(range(22, 26)),
    list(range(0, 9)),
    list(range(30, 38)),
    list(range(33, 40)),
]


def grown(map, **kwargs):
    settings = {"place_points": 1000, "place_max_keyframes": 100, "place_min_shared": 3, "place_min_new_points": 0.0}
    return GrownClusterer(map, 8, **{**settings, **kwargs})


def test_grown_exact_keyframes_ranked_by_shared_points():
    map = chain_map(GRAPH)
    places = grown(map)(np.array([0]))
    assert len(places) == 1
    place = places[0]
    # kf4 shares 9 points with the place, kf1 6; after kf1, kf3 shares 4 (kf2 only 2 < k = 3).
    assert place.prior_frames.tolist() == [0, 4, 1, 3]
    assert place.num_retrieved == 1 and place.num_grown == 3
    assert sorted(place.point_indices.tolist()) == list(range(0, 14)) + list(range(22, 26))
    assert len(set(place.point_indices.tolist())) == len(place.point_indices)
    assert place.prior_frames.dtype == np.int32 and place.point_indices.dtype == np.int32
    # k = 2 lets kf2 in too, after kf3 (2 shared points against kf3's 4).
    assert grown(map, place_min_shared=2)(np.array([0]))[0].prior_frames.tolist() == [0, 4, 1, 3, 2]


def test_grown_point_and_keyframe_budgets():
    map = chain_map(GRAPH)
    # 10 seed points, kf4 adds none, kf1 4 (14), kf3 4 would make 18 > 16: stops before it.
    place = grown(map, place_points=16)(np.array([0]))[0]
    assert place.prior_frames.tolist() == [0, 4, 1]
    assert place.num_points == 14 <= 16
    place = grown(map, place_max_keyframes=2)(np.array([0]))[0]
    assert place.prior_frames.tolist() == [0, 4]
    # Retrieved frames are never dropped, even over the budget.
    place = grown(map, place_points=5)(np.array([0, 1]))[0]
    assert place.prior_frames.tolist() == [0, 1] and place.num_points == 14


def test_grown_skips_near_duplicate_keyframes():
    map = chain_map(GRAPH)
    # kf4 adds 0 of its 9 points to kf0's place: skipped for kf1 (4 new of 10), then kf3 (4 of 8).
    place = grown(map, place_min_new_points=0.3)(np.array([0]))[0]
    assert place.prior_frames.tolist() == [0, 1, 3]
    # The keyframe budget goes to coverage: 2 keyframes hold 14 points, not kf4's 10.
    place = grown(map, place_min_new_points=0.3, place_max_keyframes=2)(np.array([0]))[0]
    assert place.prior_frames.tolist() == [0, 1] and place.num_points == 14
    # At 0.6 kf1 (0.4 new) is skipped too, and nothing else reaches the place.
    assert grown(map, place_min_new_points=0.6)(np.array([0]))[0].prior_frames.tolist() == [0]


def test_grown_places_stay_disjoint_and_ranked():
    map = chain_map(GRAPH)
    # Two places: kf0 + kf1 (retrieved together, ranked first: 2 frames) and kf5.
    places = grown(map)(np.array([5, 0, 1]))
    assert [p.prior_frames[: p.num_retrieved].tolist() for p in places] == [[0, 1], [5]]
    assert places[0].prior_frames.tolist() == [0, 1, 4, 3]
    assert places[1].prior_frames.tolist() == [5, 6]
    frames = np.concatenate([p.prior_frames for p in places])
    points = np.concatenate([p.point_indices for p in places])
    assert len(set(frames.tolist())) == len(frames) and len(set(points.tolist())) == len(points)
    # A keyframe retrieved for another place is not grown into: kf4 stays with its own place.
    places = grown(map)(np.array([0, 5, 4]))
    assert [sorted(p.prior_frames.tolist()) for p in places] == [[0, 1, 3, 4], [5, 6]]
    assert all(p.num_grown == 2 or p.num_grown == 1 for p in places)


def test_grown_state_reset_and_empty():
    map = chain_map(GRAPH)
    clusterer = grown(map)
    assert clusterer([]) == []
    first = [p.prior_frames.tolist() for p in clusterer(np.array([0, 5]))]
    assert [p.prior_frames.tolist() for p in clusterer(np.array([0, 5]))] == first
    assert (clusterer._frame_owner == -1).all() and (clusterer._grow_point_owner == -1).all()
    assert (clusterer._score == 0).all() and (clusterer._seen == 0).all()


def test_diverse_prior_skips_frames_that_add_few_points():
    map = chain_map(GRAPH)
    clusterer = grown(map, prior_candidates=5, prior_min_new_points=0.3)
    assert clusterer.num_candidates(2) == 5 and clusterer.num_candidates(8) == 8
    # kf4 adds 0 new points to kf0: skipped for kf1 (4 of 10 new), then kf2 (8 of 10 new).
    assert clusterer.select_prior(np.array([0, 4, 1, 2]), 3).tolist() == [0, 1, 2]
    # At 0.5, kf1 after kf0 and kf2 (4 of 10 new) is skipped too; too few diverse candidates
    # for N = 3: the skipped ones fill up, best first.
    strict = grown(map, prior_candidates=5, prior_min_new_points=0.5)
    assert strict.select_prior(np.array([0, 4, 2, 1]), 3).tolist() == [0, 2, 4]
    # As many candidates as N: nothing to choose from, the candidates as given.
    assert clusterer.select_prior(np.array([0, 4, 1]), 3).tolist() == [0, 4, 1]
    assert clusterer.select_prior(np.array([], np.int32), 3).tolist() == []
    assert (clusterer._seen == 0).all()
    # No diversity asked: the first N, as the paper.
    assert grown(map).select_prior(np.array([0, 4, 1]), 2).tolist() == [0, 4]


def test_make_clusterer_policies():
    from hierloc.config import LocalizerConfig

    map = chain_map(GRAPH)
    paper = make_clusterer(map, LocalizerConfig(places="paper"), 8)
    assert type(paper) is Clusterer and paper.num_candidates(10) == 10
    assert [p.prior_frames.tolist() for p in paper(np.array([0, 4]))] == [[0, 4]]
    config = LocalizerConfig(places="grown", place_min_shared=3, place_min_new_points=0.0, prior_candidates=30, prior_min_new_points=0.25)
    clusterer = make_clusterer(map, config, 8)
    assert isinstance(clusterer, GrownClusterer) and clusterer.num_candidates(10) == 30
    assert clusterer(np.array([0]))[0].prior_frames.tolist() == [0, 4, 1, 3]
    with pytest.raises(ValueError, match="places"):
        make_clusterer(map, LocalizerConfig(places="merged"), 8)
