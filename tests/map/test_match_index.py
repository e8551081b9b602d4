"""The matching vocabulary (hierloc.localize.match_index): the same matches as exact search where the words
separate the points, no match its own candidates' ratio test or mutual check refuses, and the map
arrays checked at load."""

from types import SimpleNamespace

import numpy as np
import pytest

from hierloc.config import MatchingConfig
from hierloc.localize import match_index
from hierloc.localize.match_index import WordIndex, WordSearch, _word_search, assign_words, build_match_words
from hierloc.localize.matching import Matcher
from hierloc.map import MapError


def sift_like(rng, n):
    d = rng.gamma(0.6, 30.0, size=(n, 128))
    d[rng.random((n, 128)) < 0.3] = 0
    return np.clip(d, 0, 255).astype(np.uint8)


def vocabulary_map(points, words, points_word):
    return SimpleNamespace(points_descriptor=points, arrays={"match_words": words, "points_word": points_word})


def config(rule="mutual", index_words=2, **kwargs):
    return MatchingConfig(epsilon=3.0, ratio=0.8, rule=rule, index_words=index_words, index_min_points=0, **kwargs)


def clustered_case(rng, clusters=8, per_cluster=60):
    """Points in well-separated clusters (each a distinct block of bytes), queries noisy copies of
    some points and random vectors inside the clusters: every near neighbour shares a word."""
    centres = np.zeros((clusters, 128))
    for c in range(clusters):
        centres[c, 16 * c : 16 * c + 16] = 200.0
    labels = np.repeat(np.arange(clusters), per_cluster)
    points = np.clip(centres[labels] + rng.normal(0, 12, (len(labels), 128)), 0, 255).astype(np.uint8)
    copies = rng.choice(len(points), 120, replace=False)
    noisy = np.clip(points[copies].astype(int) + rng.integers(-4, 5, (120, 128)), 0, 255).astype(np.uint8)
    others = np.clip(centres[rng.integers(0, clusters, 60)] + rng.normal(0, 12, (60, 128)), 0, 255).astype(np.uint8)
    return points, np.concatenate([noisy, others]), centres.astype(np.float32)


@pytest.mark.parametrize("rule", ["ratio", "mutual"])
def test_index_gives_exact_matches_on_separated_words(rule):
    rng = np.random.default_rng(1)
    points, query, centres = clustered_case(rng)
    words, points_word = build_match_words(points, 8)
    # k-means found the clusters: each word is one cluster
    truth = assign_words(points, centres)
    assert len({(a, b) for a, b in zip(points_word.tolist(), truth.tolist())}) == 8
    place = rng.permutation(len(points)).astype(np.int32)
    exact = Matcher(vocabulary_map(points, words, points_word), config(rule, index_words=0), len(query))
    indexed = Matcher(vocabulary_map(points, words, points_word), config(rule, index_words=2), len(query))
    eq, ep, ed = (a.copy() for a in exact(query, place))
    assert exact.last_method == "exact"
    iq, ip, idist = indexed(query, place)
    assert indexed.last_method == "index"
    got, want = sorted(zip(iq.tolist(), ip.tolist())), sorted(zip(eq.tolist(), ep.tolist()))
    assert got == want and len(want) >= 100  # the noisy copies match
    np.testing.assert_allclose(np.sort(idist), np.sort(ed), rtol=1e-4, atol=1e-2)


def test_index_matches_pass_the_ratio_test_and_mutual_check_of_what_they_compared():
    """Real-looking descriptors, many words: every match is its keypoint's nearest among its words'
    points by the ratio, and no keypoint that compared the point is nearer to it (numpy reference)."""
    rng = np.random.default_rng(2)
    points = sift_like(rng, 3000)
    query = np.concatenate([np.clip(points[:300].astype(int) + rng.integers(-10, 11, (300, 128)), 0, 255), sift_like(rng, 300)])
    query = query.astype(np.uint8)
    words, points_word = build_match_words(points, 64)
    cfg = config("mutual", index_words=3)
    matcher = Matcher(vocabulary_map(points, words, points_word), cfg, len(query))
    place = rng.permutation(len(points))[:2500].astype(np.int32)
    q, p, _ = matcher(query, place)
    assert matcher.last_method == "index" and len(q) > 150
    qf, pf, wf = query.astype(np.float64), points.astype(np.float64), words.astype(np.float64)
    nearest_words = np.argsort(((qf[:, None] - wf[None]) ** 2).sum(-1), axis=1, kind="stable")[:, :3]
    compared = np.zeros((len(query), len(place)), bool)
    for i in range(len(query)):
        compared[i] = np.isin(points_word[place], nearest_words[i])
    d = np.sqrt(((qf[:, None] - pf[place][None]) ** 2).sum(-1))
    d[~compared] = np.inf
    local = {int(g): j for j, g in enumerate(place)}
    for query_index, point in zip(q.tolist(), p.tolist()):
        row = d[query_index]
        j = local[point]
        order = np.argsort(row, kind="stable")
        assert order[0] == j or row[order[0]] == row[j]
        assert row[j] < 0.8 * row[order[1]] * (1 + 1e-5)  # the ratio test on its candidates
        assert (d[:, j][compared[:, j]] >= row[j] * (1 - 1e-5)).all()  # the mutual check on its keypoints
    # and it keeps most of exact search's matches here (soft assignment, 3 of 64 words)
    exact = Matcher(vocabulary_map(points, words, points_word), config("mutual", index_words=0), len(query))
    eq, ep, _ = exact(query, place)
    kept = len(set(zip(q.tolist(), p.tolist())) & set(zip(eq.tolist(), ep.tolist()))) / len(eq)
    assert kept > 0.8


def test_a_uint8_map_is_searched_as_stored_with_its_float32_copys_matches():
    # the place's rows go to the word search as the map stores them (uint8, widened as the kernel reads
    # them): the same matches, distances and ratios as a float32 copy of the map, whose rows are widened first
    rng = np.random.default_rng(5)
    points = sift_like(rng, 2000)
    query = np.clip(points[:400].astype(int) + rng.integers(-12, 13, (400, 128)), 0, 255).astype(np.uint8)
    words, points_word = build_match_words(points, 32)
    place = rng.permutation(len(points))[:1500].astype(np.int32)
    results = []
    for table in (points, points.astype(np.float32)):
        matcher = Matcher(vocabulary_map(table, words, points_word), config("mutual", index_words=3), len(query))
        results.append([a.copy() for a in matcher(query, place)])
        assert matcher.last_method == "index"
    assert len(results[0][0]) > 100
    for stored, widened in zip(*results):
        np.testing.assert_array_equal(stored, widened)


def test_the_word_search_scans_a_words_queries_four_at_a_time_as_it_scans_them_one_by_one():
    # 40 queries, 3 words each of 6 (crowded: each word is among ~20 queries' words), 60 place
    # points sorted by word; the result written out query by query in numpy
    rng = np.random.default_rng(5)
    num_words, dim = 6, 16
    query = rng.normal(size=(40, dim)).astype(np.float32)
    query_words = np.array([rng.choice(num_words, 3, replace=False) for _ in range(40)], np.int32)
    query_words[7, 2] = -1  # fewer words than the others
    point_word = np.sort(rng.integers(0, num_words, 60))
    place = rng.normal(size=(60, dim)).astype(np.float32)
    place[11] = place[10]  # an exact twin: a query nearest to it has no ratio
    word_start = np.searchsorted(point_word, np.arange(num_words + 1)).astype(np.int64)
    best1, best2 = np.empty(40, np.float32), np.empty(40, np.float32)
    index1, column_min = np.empty(40, np.int32), np.empty(60, np.float32)
    _word_search(
        query, query_words, place, word_start, best1, best2, index1, column_min, np.empty(num_words + 1, np.int64), np.empty(120, np.int32)
    )
    dist = ((query[:, None, :].astype(np.float64) - place[None, :, :]) ** 2).sum(-1)
    compared = np.zeros_like(dist, bool)
    for i, words in enumerate(query_words):
        compared[i] = np.isin(point_word, words[words >= 0])
    masked = np.where(compared, dist, np.inf)
    order = np.sort(masked, axis=1)
    np.testing.assert_allclose(best1, order[:, 0], rtol=1e-5)
    np.testing.assert_allclose(best2, order[:, 1], rtol=1e-5)
    nearest = np.where(np.isfinite(order[:, 1]), masked.argmin(axis=1), -1)
    twins = np.isin(nearest, [10, 11])  # either twin is the nearest, the ratio test refuses both
    assert (index1[~twins] == nearest[~twins]).all() and np.isin(index1[twins], [10, 11]).all()
    np.testing.assert_allclose(column_min, masked.min(axis=0), rtol=1e-5)
    assert (np.bincount(query_words[query_words >= 0], minlength=num_words) >= 4).all()  # every word scans a group of four


def test_a_split_over_two_cores_gives_the_one_threads_words_and_matches(monkeypatch):
    # a frame's queries in two halves, one on the second core's worker (forced here: CI may have one)
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(6)
    num_words, dim, count = 16, 32, 700  # over SPLIT_MIN_QUERIES
    words = rng.normal(size=(num_words, dim)).astype(np.float32)
    query = rng.normal(size=(count, dim)).astype(np.float32)
    place = rng.normal(size=(300, dim)).astype(np.float32)
    point_word = np.sort(rng.integers(0, num_words, 300)).astype(np.int32)
    word_start = np.searchsorted(point_word, np.arange(num_words + 1)).astype(np.int64)

    def run():
        index = WordIndex(words, point_word, 3, count, 300)
        query_words = index.assign(query).copy()
        out = [np.empty(count, np.float32), np.empty(count, np.float32), np.empty(count, np.int32), np.empty(300, np.float32)]
        WordSearch(num_words)(query, query_words, place, word_start, *out)
        return [query_words, *out]

    monkeypatch.setattr(match_index, "second_core", lambda: None)
    alone = run()
    pool = ThreadPoolExecutor(1)
    submitted = []
    monkeypatch.setattr(match_index, "second_core", lambda: submitted.append(1) or pool)
    try:
        split = run()
    finally:
        pool.shutdown()
    assert len(submitted) == 2  # the assignment and the search were split
    for mine, theirs in zip(alone, split):
        np.testing.assert_array_equal(mine, theirs)
    assert (alone[3] < np.inf).sum() > 200  # most place points compared by some query


def test_small_places_epsilon_zero_and_maps_without_words_match_exactly():
    rng = np.random.default_rng(3)
    points = sift_like(rng, 400)
    words, points_word = build_match_words(points, 16)
    query = points[:50]
    with_words = vocabulary_map(points, words, points_word)
    small = Matcher(with_words, MatchingConfig(epsilon=3.0, index_words=4, index_min_points=1000), 50)
    small(query, np.arange(400, dtype=np.int32))
    assert small.last_method == "exact"
    big = Matcher(with_words, MatchingConfig(epsilon=3.0, index_words=4, index_min_points=100), 50)
    big(query, np.arange(400, dtype=np.int32), 0.0)
    assert big.last_method == "exact"  # epsilon 0: exact, as in the paper
    big(query, np.arange(400, dtype=np.int32))
    assert big.last_method == "index"
    without = Matcher(SimpleNamespace(points_descriptor=points), MatchingConfig(epsilon=3.0, index_min_points=0), 50)
    without(query, np.arange(400, dtype=np.int32))
    assert without.last_method == "exact"


def test_vocabulary_is_deterministic_and_capped():
    rng = np.random.default_rng(4)
    points = sift_like(rng, 200)
    a, wa = build_match_words(points, 256)
    b, wb = build_match_words(points, 256)
    assert len(a) == 50  # at most points / 4 words
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(wa, wb)
    assert wa.min() >= 0 and wa.max() < len(a)


def test_map_checks_the_vocabulary_at_load(tmp_path):
    from helpers import small_map

    from hierloc.map import Map

    m = small_map(num_points=40)
    words, points_word = build_match_words(m.points_descriptor, 4)
    good = m.with_arrays(match_words=words, points_word=points_word)
    good.save(tmp_path / "good")
    loaded = Map.load(tmp_path / "good")
    np.testing.assert_array_equal(loaded.arrays["points_word"], points_word)
    with pytest.raises(MapError, match="points_word.npy: word index out of range"):
        m.with_arrays(match_words=words, points_word=np.full(m.num_points, 4, np.int32))
    with pytest.raises(MapError, match="points_word.npy: the matching vocabulary needs both"):
        m.with_arrays(match_words=words)
    with pytest.raises(MapError, match="points_word.npy: shape"):
        m.with_arrays(match_words=words, points_word=points_word[:-1])


def test_map_build_stores_the_vocabulary_and_map_index_replaces_it(templering_map, tmp_path, run_hierloc):
    import shutil

    from hierloc.map import Map

    built = Map.load(templering_map)
    assert len(built.arrays["match_words"]) == min(256, built.num_points // 4)  # build.match_words, capped
    copy = tmp_path / "map"
    shutil.copytree(templering_map, copy)
    status, out, err = run_hierloc("map", "index", copy, "--words", "8")
    assert status == 0, err
    indexed = Map.load(copy)
    assert indexed.arrays["match_words"].shape == (8, 128) and indexed.arrays["points_word"].max() < 8
    status, _, err = run_hierloc("map", "index", copy, "--words", "0")
    assert status != 0 and "--words must be >= 1" in err
