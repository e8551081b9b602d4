import numpy as np
import pytest

from hierloc.config import MatchingConfig
from hierloc.matching import Matcher, flann_checks, match_descriptors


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
    config = MatchingConfig(epsilon=0.0, ratio=0.8, max_place_points=num_points)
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
    config = MatchingConfig(epsilon=0.0, max_place_points=9000, exact_points_per_check=0)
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
    config = MatchingConfig(epsilon=3.0, max_place_points=20000)  # 20k > 100 x 64 checks: FLANN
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
    matcher = Matcher(FakeMap(np.zeros((10, 128), np.uint8)), MatchingConfig(max_place_points=10), max_queries=4)
    assert matcher.exact_limit(0.0) == 10
    assert matcher.exact_limit(9.0) == 2600 and matcher.exact_limit(3.0) == 6400 and matcher.exact_limit(0.5) == 17100
