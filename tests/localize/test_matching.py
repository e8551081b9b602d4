from dataclasses import replace

import numpy as np
import pytest

from hierloc.config import MatchingConfig
from hierloc.localize.matching import Matcher, flann_checks, match_descriptors


class FakeMap:
    def __init__(self, descriptors):
        self.points_descriptor = descriptors


def sift_like(rng, n):
    # Sparse non-negative vectors with SIFT's range, not uniform noise (which makes every
    # distance nearly equal).
    d = rng.gamma(0.6, 30.0, size=(n, 128))
    d[rng.random((n, 128)) < 0.3] = 0
    return np.clip(d, 0, 255).astype(np.uint8)


def brute_force(query, points, ratio):
    d = np.sqrt(((query[:, None, :].astype(np.float64) - points[None].astype(np.float64)) ** 2).sum(-1))
    order = np.argsort(d, axis=1, kind="stable")
    d1 = d[np.arange(len(query)), order[:, 0]]
    d2 = d[np.arange(len(query)), order[:, 1]] if points.shape[0] > 1 else np.full(len(query), np.inf)
    keep = d1 < ratio * d2
    return np.flatnonzero(keep), order[keep, 0], d1[keep]


@pytest.mark.slow
@pytest.mark.parametrize("num_points", [1, 2, 300, 5000])
def test_exact_equals_brute_force(num_points):
    rng = np.random.default_rng(num_points)
    points = sift_like(rng, num_points)
    # Queries: noisy copies of some points (real matches) plus unrelated descriptors.
    true = rng.integers(0, num_points, 150)
    noisy = np.clip(points[true].astype(int) + rng.integers(-12, 13, (150, 128)), 0, 255).astype(np.uint8)
    query = np.concatenate([noisy, sift_like(rng, 100)])
    config = MatchingConfig(epsilon=0.0, ratio=0.8, max_place_points=num_points, rule="ratio")
    matcher = Matcher(FakeMap(points), config, max_queries=len(query))
    # A place is an arbitrary subset of the map in arbitrary order: map indices must come back.
    order = rng.permutation(num_points).astype(np.int32)
    q, p, d = matcher(query, order)
    eq, ep, ed = brute_force(query, points[order], 0.8)
    np.testing.assert_array_equal(q, eq)
    np.testing.assert_array_equal(p, order[ep])
    np.testing.assert_allclose(d, ed, rtol=1e-4, atol=1e-2)
    assert matcher.last_method == "exact"
    if num_points >= 300:
        # The noisy copies match their source point.
        recovered = np.mean(p[q < 150] == true[q[q < 150]])
        assert recovered > 0.9


def test_exact_across_chunks_and_epsilon_zero_above_threshold():
    rng = np.random.default_rng(3)
    points = sift_like(rng, 9000)  # > CHUNK: several BLAS blocks
    query = np.concatenate([points[:80], sift_like(rng, 40)])
    config = MatchingConfig(epsilon=0.0, max_place_points=9000, exact_points_per_check=0, rule="ratio")
    matcher = Matcher(FakeMap(points), config, max_queries=200)
    q, p, d = matcher(query, np.arange(9000, dtype=np.int32))
    eq, ep, ed = brute_force(query, points, config.ratio)
    assert matcher.last_method == "exact"
    np.testing.assert_array_equal(q, eq)
    np.testing.assert_array_equal(p, ep)
    assert (p[:80] == np.arange(80)).all() and np.allclose(d[:80], 0)


def test_approximate_path_finds_most_true_neighbours():
    rng = np.random.default_rng(4)
    points = sift_like(rng, 20000)
    true = rng.integers(0, 20000, 300)
    query = np.clip(points[true].astype(int) + rng.integers(-6, 7, (300, 128)), 0, 255).astype(np.uint8)
    config = MatchingConfig(epsilon=3.0, max_place_points=20000, rule="ratio")  # 20k > 100 x 64 checks: FLANN
    matcher = Matcher(FakeMap(points), config, max_queries=300)
    q, p, _ = matcher(query, np.arange(20000, dtype=np.int32))
    assert matcher.last_method == "flann"
    assert len(q) > 200
    assert np.mean(p == true[q]) > 0.9


def test_flann_checks_ladder():
    assert flann_checks(0.5, 256) == 171
    assert flann_checks(3.0, 256) == 64
    assert flann_checks(9.0, 256) == 26
    assert flann_checks(1000.0, 256) == 16


def test_shapes_empty_and_truncation():
    rng = np.random.default_rng(5)
    points = sift_like(rng, 50)
    matcher = Matcher(FakeMap(points), MatchingConfig(max_place_points=20), max_queries=10)
    q, p, d = matcher(np.zeros((0, 128), np.uint8), np.arange(50, dtype=np.int32))
    assert q.shape == p.shape == d.shape == (0,)
    q, p, d = matcher(points[:5], np.zeros(0, np.int32))
    assert len(q) == 0
    q, p, d = matcher(points[:12], np.arange(50, dtype=np.int32))  # 12 > max_queries, 50 > max points
    assert matcher.last_truncated
    assert q.dtype == np.int32 and p.dtype == np.int32 and d.dtype == np.float32
    assert len(q) <= 10 and (p < 20).all()
    with pytest.raises(ValueError, match="128"):
        matcher(np.zeros((3, 64), np.uint8), np.arange(5, dtype=np.int32))


def test_one_shot_helper():
    rng = np.random.default_rng(6)
    points = sift_like(rng, 100)
    q, p, _ = match_descriptors(points[:10], points)
    assert (q == np.arange(10)).all() and (p == np.arange(10)).all()


def test_exact_limit_follows_epsilon():
    config = MatchingConfig(max_place_points=10, exact_points_per_check=100)  # the ratio test's (paper)
    matcher = Matcher(FakeMap(np.zeros((10, 128), np.uint8)), config, max_queries=4)
    assert matcher.exact_limit(0.0) == 10
    assert matcher.exact_limit(9.0) == 2600 and matcher.exact_limit(3.0) == 6400 and matcher.exact_limit(0.5) == 17100
    mutual = Matcher(FakeMap(np.zeros((10, 128), np.uint8)), MatchingConfig(max_place_points=10), max_queries=4)  # default: 250
    assert mutual.exact_limit(9.0) == 6500 and mutual.exact_limit(3.0) == 16000 and mutual.exact_limit(0.5) == 42750


# --- per-observation descriptors and the mutual check (issue 8) -----------------------------------
def observation_map(rng, num_points=40):
    """Two keyframes observing the same points; each observation has its own descriptor, the
    second keyframe's far from the first's (another viewpoint)."""
    from hierloc.geometry import Camera
    from hierloc.map import Map

    first = sift_like(rng, num_points)
    second = sift_like(rng, num_points)
    camera = Camera.from_string("PINHOLE 640 480 500 500 320 240")
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = 1.0
    obs_keyframe = np.repeat([0, 1], num_points)
    obs_point = np.tile(np.arange(num_points), 2)
    built = Map.from_observations(
        ["a.png", "b.png"],
        [camera],
        np.zeros(2, np.int32),
        poses,
        rng.normal(size=(num_points, 3)),
        points_descriptor=first,  # the "medoid": the first keyframe's descriptor
        obs_keyframe=obs_keyframe,
        obs_point=obs_point,
        obs_xy=rng.uniform(0, 400, (2 * num_points, 2)),
        obs_descriptor=np.concatenate([first, second]),
    )
    return built, first, second


def test_observations_match_the_view_the_medoid_misses():
    rng = np.random.default_rng(7)
    built, first, second = observation_map(rng)
    # Queries: noisy copies of the second keyframe's view of points 0..19.
    query = np.clip(second[:20].astype(int) + rng.integers(-8, 9, (20, 128)), 0, 255).astype(np.uint8)
    medoid = Matcher(built, MatchingConfig(epsilon=0.0, descriptors="medoid"), 20)
    q, p, _ = medoid(query, np.arange(built.num_points, dtype=np.int32))
    assert np.sum(p == q) < 6  # against the first view's descriptors: mostly lost
    matcher = Matcher(built, MatchingConfig(epsilon=0.0, descriptors="observations"), 20, max_frames=2)
    q, p, d, ratio = matcher.match_frames(query, np.array([0, 1], dtype=np.int32))
    assert len(q) >= 18
    assert (p == q).all()  # point i from query i, global point indices
    assert (ratio >= 0).all() and (ratio < 0.8).all()
    assert q.dtype == np.int32 and p.dtype == np.int32 and d.shape == q.shape


def test_observations_pool_a_pair_once_and_keep_its_best_ratio():
    rng = np.random.default_rng(8)
    built, first, _ = observation_map(rng)
    # Make both keyframes' descriptors of point 0 near-identical: the query matches point 0 in
    # both; the pair must come back once.
    arrays = dict(built.arrays)
    obs = np.array(arrays["keyframe_obs_descriptor"])
    obs[built.num_points] = obs[0]
    built = built.with_arrays(keyframe_obs_descriptor=obs)
    matcher = Matcher(built, MatchingConfig(epsilon=0.0, descriptors="observations"), 5, max_frames=2)
    q, p, _, _ = matcher.match_frames(first[:1], np.array([0, 1], dtype=np.int32))
    assert list(zip(q.tolist(), p.tolist())) == [(0, 0)]


def test_observations_empty_query_and_missing_array():
    rng = np.random.default_rng(9)
    built, _, _ = observation_map(rng)
    matcher = Matcher(built, MatchingConfig(epsilon=0.0, descriptors="observations"), 5, max_frames=2)
    q, p, d, r = matcher.match_frames(np.zeros((0, 128), np.uint8), np.array([0, 1], dtype=np.int32))
    assert len(q) == len(p) == len(d) == len(r) == 0
    plain = Matcher(FakeMap(sift_like(rng, 10)), MatchingConfig(), 5)
    with pytest.raises(ValueError, match="rebuild"):
        plain.match_frames(np.zeros((1, 128), np.uint8), np.array([0], dtype=np.int32))


def test_mutual_check_keeps_only_the_nearest_query_of_a_point():
    rng = np.random.default_rng(10)
    points = sift_like(rng, 50)
    near = np.clip(points[3].astype(int) + rng.integers(-3, 4, 128), 0, 255).astype(np.uint8)
    far = np.clip(points[3].astype(int) + rng.integers(-12, 13, 128), 0, 255).astype(np.uint8)
    query = np.stack([far, near])
    ratio_only = Matcher(FakeMap(points), MatchingConfig(epsilon=0.0, rule="ratio"), 2)
    q, p, _ = ratio_only(query, np.arange(50, dtype=np.int32))
    assert sorted(q.tolist()) == [0, 1] and (p == 3).all()
    mutual = Matcher(FakeMap(points), MatchingConfig(epsilon=0.0, rule="mutual"), 2)
    q, p, d = mutual(query, np.arange(50, dtype=np.int32))
    assert q.tolist() == [1] and p.tolist() == [3]
    expected = np.linalg.norm(near.astype(float) - points[3].astype(float))
    assert d[0] == pytest.approx(expected, rel=1e-5)


def test_mutual_check_after_flann_keeps_the_nearest_query_only():
    """Approximate forward search, exact reverse check: every point has an exact copy among the
    queries (a k-d tree always finds a copy: it lies in the leaf the query descends to), so a
    noisy second query of a point fails the mutual check whatever FLANN returns for it."""
    rng = np.random.default_rng(11)
    points = sift_like(rng, 300)
    noisy = np.clip(points[:50].astype(int) + rng.integers(-4, 5, (50, 128)), 0, 255).astype(np.uint8)
    query = np.concatenate([points, noisy])
    # exact_points_per_check 0: FLANN above 2 points, so a small place exercises it.
    config = MatchingConfig(epsilon=3.0, max_place_points=300, exact_points_per_check=0, rule="ratio")
    ratio_only = Matcher(FakeMap(points), config, len(query))
    q, p, _ = ratio_only(query, np.arange(300, dtype=np.int32))
    assert ratio_only.last_method == "flann"
    assert (q >= 300).sum() > 25  # the noisy copies pass the ratio test alone
    mutual = Matcher(FakeMap(points), replace(config, rule="mutual"), len(query))
    order = rng.permutation(300).astype(np.int32)  # global point indices must come back
    q, p, d = mutual(query, order)
    assert mutual.last_method == "flann+reverse"
    np.testing.assert_array_equal(q, np.arange(300))
    np.testing.assert_array_equal(p, np.arange(300))
    np.testing.assert_array_equal(d, 0.0)
    assert len(mutual.last_ratio) == 300 and (mutual.last_ratio == 0).all()
    # no forward match at all: the reverse check sees an empty set
    q, p, d = mutual(sift_like(rng, 3) // 255, order)
    assert q.shape == p.shape == d.shape and len(q) <= 3


def test_mutual_flann_matches_most_true_neighbours_on_a_large_place():
    rng = np.random.default_rng(12)
    points = sift_like(rng, 20000)
    true = rng.choice(20000, 300, replace=False)
    query = np.concatenate(
        [np.clip(points[true].astype(int) + rng.integers(-6, 7, (300, 128)), 0, 255).astype(np.uint8), sift_like(rng, 200)]
    )
    config = MatchingConfig(epsilon=3.0, max_place_points=20000, rule="mutual")
    matcher = Matcher(FakeMap(points), config, max_queries=len(query))
    q, p, _ = matcher(query, np.arange(20000, dtype=np.int32))
    assert matcher.last_method == "flann+reverse"
    planted = q < 300
    assert planted.sum() > 250 and np.mean(p[planted] == true[q[planted]]) > 0.95
    exact = Matcher(FakeMap(points), replace(config, epsilon=0.0), max_queries=len(query))
    eq, ep, _ = exact(query, np.arange(20000, dtype=np.int32))
    assert exact.last_method == "exact"
    # every approximate mutual match that the exact search also has is the same pair
    agree = set(zip(q.tolist(), p.tolist())) & set(zip(eq.tolist(), ep.tolist()))
    assert len(agree) > 0.9 * len(eq)


def test_mutual_flann_path_allocates_no_place_sized_arrays():
    """The reverse check runs in the preallocated buffers: what a call allocates is OpenCV's (the
    trees, not traced; the Q x 2 outputs, 16 bytes a query), not a Q x matches product."""
    import tracemalloc

    rng = np.random.default_rng(13)
    points = sift_like(rng, 5000)
    query = np.concatenate([points[:400], sift_like(rng, 600)])
    matcher = Matcher(FakeMap(points), MatchingConfig(epsilon=9.0, rule="mutual", max_place_points=5000, exact_points_per_check=0), 1000)
    indices = np.arange(5000, dtype=np.int32)
    matcher(query, indices)
    tracemalloc.start()
    peaks = []
    for _ in range(3):
        tracemalloc.reset_peak()
        start, _ = tracemalloc.get_traced_memory()
        q, _, _ = matcher(query, indices)
        peaks.append(tracemalloc.get_traced_memory()[1] - start)
    tracemalloc.stop()
    assert matcher.last_method == "flann+reverse" and len(q) >= 390
    assert max(peaks) < 100_000, peaks  # the product alone would be 1000 x 400 x 4 = 1.6 MB
