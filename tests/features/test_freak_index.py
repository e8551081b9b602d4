"""The FREAK index of the Direct+FREAK baseline (hierloc.eval.freak_index): recall against brute force, shapes, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.eval.freak_index import NO_NEIGHBOUR, FreakIndex, FreakIndexConfig, hamming_two_nearest


def _planted(rng, num_points=4000, num_queries=400, flip=0.10):
    """Random 512-bit points; each query a copy of a point with `flip` of its bits flipped."""
    points = rng.integers(0, 256, (num_points, 64), dtype=np.uint8)
    truth = rng.choice(num_points, num_queries, replace=False)
    bits = np.unpackbits(points[truth], axis=1)
    bits ^= (rng.random(bits.shape) < flip).astype(np.uint8)
    return points, np.packbits(bits, axis=1), truth


def test_lsh_index_recall_against_brute_force():
    """LSH is approximate. At 10 % flipped bits (~51 of 512; real ratio-test matches are closer)
    the collision probability of 12 tables of 24-bit keys with 1-bit probes gives an expected
    recall of 1 - (1 - 0.9**24 - 24 * 0.1 * 0.9**23)**12 = 0.98 (FLANN picks the key bits at
    random, so it varies run to run: 0.96-0.99 seen); the floor is 0.9. Distances are exact."""
    points, queries, truth = _planted(np.random.default_rng(1))
    exact_index, exact_best, _ = hamming_two_nearest(queries, points)
    assert (exact_index == truth).all()  # planted neighbours are the true nearest
    index = FreakIndex(points)
    found, best, second = index.two_nearest(queries)
    recall = float((found == exact_index).mean())
    assert recall >= 0.9, recall
    hit = found == exact_index
    np.testing.assert_array_equal(best[hit], exact_best[hit])
    assert (second[hit] >= best[hit]).all()
    # a returned neighbour's distance is its true Hamming distance
    got = found >= 0
    true_distance = np.unpackbits(queries[got] ^ points[found[got]], axis=1).sum(1)
    np.testing.assert_array_equal(best[got], true_distance)


def test_brute_index_is_exact_and_lsh_on_far_queries_misses():
    rng = np.random.default_rng(2)
    points, queries, _ = _planted(rng, 500, 50)
    exact = hamming_two_nearest(queries, points)
    brute = FreakIndex(points, FreakIndexConfig(kind="brute")).two_nearest(queries)
    for a, b in zip(exact, brute):
        np.testing.assert_array_equal(a, b)
    # Unrelated random queries (~256 bits from everything) share no bucket: LSH reports no neighbour
    # for most, where the exact scan always has one. That is the approximation, stated.
    far = rng.integers(0, 256, (50, 64), dtype=np.uint8)
    index, best, _ = FreakIndex(points).two_nearest(far)
    assert (index == -1).mean() > 0.5 and (best[index == -1] == NO_NEIGHBOUR).all()


def test_index_shapes_and_bad_input():
    points = np.zeros((3, 64), np.uint8)
    index, best, second = FreakIndex(points).two_nearest(np.zeros((0, 64), np.uint8))
    assert index.shape == best.shape == second.shape == (0,)
    index, best, second = FreakIndex(points[:1]).two_nearest(np.zeros((2, 64), np.uint8))  # one point: exact scan
    np.testing.assert_array_equal(index, [0, 0])
    with pytest.raises(ValueError, match="Q x 64"):
        FreakIndex(points).two_nearest(np.zeros((2, 32), np.uint8))
    with pytest.raises(ValueError, match="kind"):
        FreakIndexConfig(kind="tree")
    with pytest.raises(ValueError, match="key_size"):
        FreakIndexConfig(key_size=32)
