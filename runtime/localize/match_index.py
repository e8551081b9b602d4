"""A coarse vocabulary over the map's point descriptors, with per-place inverted lists: 2D-3D
matching that compares each keypoint with a few words' points, not with every point of the place.

The idea is Active Search's (Sattler, Leibe, Kobbelt, TPAMI 2017: a visual vocabulary assigns
the query's descriptors to words and each is compared only with the 3D points of its word),
with a coarse vocabulary and soft assignment of the query, as in IVF search (Jegou et al.):

* **built once with the map** (:func:`build_match_words`): k-means (OpenCV) on the points'
  descriptors gives ``match_words`` (W x F float32, the words' centres) and each point's nearest
  word, ``points_word`` (int32 P); both are map arrays, checked at load like the others
  (:mod:`hierloc.map.schema`). A map without them matches exactly (:mod:`hierloc.localize.matching`).
* **per frame**: each query keypoint's ``matching.index_words`` nearest words (one small
  Q x W product, once per frame for all its places);
* **per place**: the place's points sorted by word (a counting sort, O(points)); each keypoint
  is compared (exact L2, numba) with the points of its words only, about
  ``index_words / W`` of the place; the ratio test and the mutual check run on what was
  compared: a keypoint's two nearest among its words' points, a point's nearest among the
  keypoints that visited its word.

What it can miss, and why that is rare for the matches that count: a point whose word is not
among the keypoint's few nearest words is never compared. A match that passes the ratio test is
much closer to its point than to anything else, so its point almost always shares one of the
keypoint's nearest words; ``hierloc-bench matching`` measures the share of exact matches kept
and the inliers against exact matching on real places. Where the second neighbour is missed the
ratio test sees a larger d2 than exact search would; the mutual check (the default rule) and
PnP's RANSAC remove what that lets through.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..numba_setup import njit
from ..threads import second_core

#: descriptors k-means sees at most (a uniform sample): the vocabulary is coarse, more adds little
KMEANS_SAMPLE = 60_000
KMEANS_ITERATIONS = 12
ASSIGN_BLOCK = 8192  # points per block when assigning the whole map to its words


def assign_words(descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Each descriptor's nearest word (int32), in blocks (BLAS)."""
    words = np.ascontiguousarray(words, dtype=np.float32)
    word_sqnorm = np.einsum("ij,ij->i", words, words)
    out = np.empty(len(descriptors), dtype=np.int32)
    for start in range(0, len(descriptors), ASSIGN_BLOCK):
        block = np.asarray(descriptors[start : start + ASSIGN_BLOCK], dtype=np.float32)
        distance = word_sqnorm[None, :] - 2.0 * (block @ words.T)
        out[start : start + len(block)] = np.argmin(distance, axis=1)
    return out


def carried_vocabulary(map, keep_point=None, added_descriptors=None) -> dict:
    """The matching vocabulary (``match_words``, ``points_word``) of a map made from ``map`` (an update,
    a merge, a prune): the words unchanged, the kept points' words (``keep_point``: a boolean mask, None:
    all), then ``added_descriptors`` (the new points', in their order) assigned to their nearest words.
    ``{}`` where ``map`` has none. Without it such a map lost the word index and the re-rank: tum_rpy_split
    grown by its second half, queries 38 -> 50 ms p50 (exact matching, issue 29)."""
    if not (map.has("match_words") and map.has("points_word")):
        return {}
    words = np.ascontiguousarray(map.match_words, dtype=np.float32)
    points_word = np.asarray(map.points_word, dtype=np.int32)
    if keep_point is not None:
        points_word = points_word[np.asarray(keep_point, dtype=bool)]
    if added_descriptors is not None and len(added_descriptors):
        points_word = np.concatenate([points_word, assign_words(np.asarray(added_descriptors), words)])
    return {"match_words": words, "points_word": np.ascontiguousarray(points_word, dtype=np.int32)}


def build_match_words(descriptors: np.ndarray, num_words: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(match_words W x F float32, points_word int32 P)``: k-means on (a sample of) the points'
    descriptors, W = ``min(num_words, P // 4)`` (at least 1), every point then assigned to its
    nearest word. Deterministic for a seed."""
    descriptors = np.asarray(descriptors)
    count = len(descriptors)
    num_words = int(max(1, min(int(num_words), count // 4)))
    if count == 0:
        return np.zeros((0, descriptors.shape[1]), np.float32), np.zeros(0, np.int32)
    rng = np.random.default_rng(seed)
    sample = descriptors if count <= KMEANS_SAMPLE else descriptors[np.sort(rng.choice(count, KMEANS_SAMPLE, replace=False))]
    sample = np.ascontiguousarray(sample, dtype=np.float32)
    cv2.setRNGSeed(int(seed))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, KMEANS_ITERATIONS, 0.5)
    _, _, centres = cv2.kmeans(sample, num_words, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    centres = np.ascontiguousarray(centres, dtype=np.float32)
    return centres, assign_words(descriptors, centres)


@njit(cache=True, nogil=True)
def _nearest_words(gram, word_sqnorm, count, out):
    """Per row of ``gram`` (q . c), the ``count`` words of smallest |c|^2 - 2 q.c, nearest first."""
    best = np.empty(count, dtype=np.float32)
    for i in range(gram.shape[0]):
        filled = 0
        for w in range(gram.shape[1]):
            d = word_sqnorm[w] - 2.0 * gram[i, w]
            if filled < count:
                k = filled
                filled += 1
            elif d < best[count - 1]:
                k = count - 1
            else:
                continue
            while k > 0 and best[k - 1] > d:  # insertion into the sorted few
                best[k] = best[k - 1]
                out[i, k] = out[i, k - 1]
                k -= 1
            best[k] = d
            out[i, k] = w
        for k in range(filled, count):
            out[i, k] = -1


@njit(cache=True, nogil=True)
def _bucket_by_word(place_word, num_words, word_start, order):
    """Counting sort of a place's points by word: ``order`` lists them word by word, the points
    of word w at ``order[word_start[w]:word_start[w + 1]]``."""
    for w in range(num_words + 1):
        word_start[w] = 0
    for j in range(place_word.shape[0]):
        word_start[place_word[j] + 1] += 1
    for w in range(num_words):
        word_start[w + 1] += word_start[w]
    fill = word_start[:num_words].copy()
    for j in range(place_word.shape[0]):
        w = place_word[j]
        order[fill[w]] = j
        fill[w] += 1


@njit(cache=True, nogil=True, fastmath=True)
def _scan_word(query, rows, first, count, place, start, stop, best1, best2, index1, column_min):
    """Queries ``rows[first:first + count]`` (``count`` <= 4, all of one word) against the place
    rows ``start:stop`` of that word: each place row read once for the four, four sums in one loop."""
    dim = query.shape[1]
    last = first + count - 1
    i0 = rows[first]
    i1 = rows[min(first + 1, last)]
    i2 = rows[min(first + 2, last)]
    i3 = rows[min(first + 3, last)]
    for j in range(start, stop):
        d0 = np.float32(0.0)
        d1 = np.float32(0.0)
        d2 = np.float32(0.0)
        d3 = np.float32(0.0)
        for t in range(dim):
            x = np.float32(place[j, t])  # the map's uint8 rows as stored (re-rank, indexed places), widened exactly
            e0 = query[i0, t] - x
            e1 = query[i1, t] - x
            e2 = query[i2, t] - x
            e3 = query[i3, t] - x
            d0 += e0 * e0
            d1 += e1 * e1
            d2 += e2 * e2
            d3 += e3 * e3
        nearest = d0
        for g in range(count):
            d = d0 if g == 0 else (d1 if g == 1 else (d2 if g == 2 else d3))
            i = rows[first + g]
            if d < best1[i]:
                best2[i] = best1[i]
                best1[i] = d
                index1[i] = j
            elif d < best2[i]:
                best2[i] = d
            nearest = min(nearest, d)
        # a select, not a branch per query: the place row's nearest query among the four
        column_min[j] = min(column_min[j], nearest)


@njit(cache=True, nogil=True, fastmath=True)
def _word_search(query, query_words, place, word_start, best1, best2, index1, column_min, word_query_start, word_queries):
    """Each query row against the place rows (sorted by word) of its words: its two smallest
    squared distances (``best1``, ``best2``, ``index1``: the row of the nearest, -1: none), and
    per place row the smallest squared distance of any query that compared it (``column_min``).
    Word by word (issue 31): the queries of a word (``word_queries[word_query_start[w]:
    word_query_start[w + 1]]``, filled here: scratch of ``len(word_start)`` and ``query_words.size``)
    are scanned four at a time against its points, each point's row read once for four. A query's
    words are distinct, so each (query, point) pair is compared once, as query by query."""
    num_words = word_start.shape[0] - 1
    num_queries = query.shape[0]
    for j in range(column_min.shape[0]):
        column_min[j] = np.inf
    for i in range(num_queries):
        best1[i] = np.inf
        best2[i] = np.inf
        index1[i] = -1
    # counting sort of the (query, word) pairs by word
    for w in range(num_words + 1):
        word_query_start[w] = 0
    for i in range(num_queries):
        for k in range(query_words.shape[1]):
            w = query_words[i, k]
            if w >= 0:
                word_query_start[w + 1] += 1
    for w in range(num_words):
        word_query_start[w + 1] += word_query_start[w]
    for i in range(num_queries):
        for k in range(query_words.shape[1]):
            w = query_words[i, k]
            if w >= 0:
                word_queries[word_query_start[w]] = i
                word_query_start[w] += 1
    for w in range(num_words, 0, -1):  # the fill moved each start to the next word's: back by one
        word_query_start[w] = word_query_start[w - 1]
    word_query_start[0] = 0
    for w in range(num_words):
        start, stop = word_start[w], word_start[w + 1]
        if start == stop:
            continue
        for first in range(word_query_start[w], word_query_start[w + 1], 4):
            count = min(4, word_query_start[w + 1] - first)
            _scan_word(query, word_queries, first, count, place, start, stop, best1, best2, index1, column_min)
    # one point compared: no ratio test possible, so no match (exact search would have had a d2)
    for i in range(num_queries):
        if not best2[i] < np.inf:
            index1[i] = -1


#: a frame's queries split in two halves, one on :func:`hierloc.threads.second_core`, from this many: below,
#: the hand-off (a submit and its result: 0.03 ms here) costs more than half of the kernel saves
SPLIT_MIN_QUERIES = 256


class WordSearch:
    """:func:`_word_search` with its scratch, sized once and grown when a call needs more, over two
    cores where there are two (:func:`hierloc.threads.second_core`): each half of the queries on its own
    thread (their best distances are their own), each with its own per-point minimum, merged after."""

    def __init__(self, num_words: int, entries: int = 0, capacity: int = 0):
        self._starts = [np.empty(num_words + 1, np.int64) for _ in range(2)]
        self._queries = [np.empty(entries, np.int32) for _ in range(2)]
        self._column_min = np.empty(capacity, np.float32)  # the second half's per-point minimum

    def __call__(self, query, query_words, place, word_start, best1, best2, index1, column_min) -> None:
        count = len(query)
        if len(self._queries[0]) < query_words.size:
            self._queries = [np.empty(query_words.size, np.int32) for _ in range(2)]
        pool = second_core() if count >= SPLIT_MIN_QUERIES else None
        if pool is None:
            _word_search(query, query_words, place, word_start, best1, best2, index1, column_min, self._starts[0], self._queries[0])
            return
        if len(self._column_min) < len(column_min):
            self._column_min = np.empty(len(column_min), np.float32)
        half, other = count // 2, self._column_min[: len(column_min)]
        pending = pool.submit(
            _word_search,
            *(query[:half], query_words[:half], place, word_start, best1[:half], best2[:half], index1[:half], other),
            *(self._starts[1], self._queries[1]),
        )
        rest = slice(half, count)
        _word_search(
            *(query[rest], query_words[rest], place, word_start, best1[rest], best2[rest], index1[rest], column_min),
            *(self._starts[0], self._queries[0]),
        )
        pending.result()
        np.minimum(column_min, other, out=column_min)


class WordIndex:
    """The map's vocabulary and the per-frame / per-place work of matching through it, with
    buffers sized once (``max_queries`` keypoints, ``capacity`` place points)."""

    def __init__(self, words: np.ndarray, points_word: np.ndarray, words_per_query: int, max_queries: int, capacity: int):
        self.words = np.ascontiguousarray(words, dtype=np.float32)
        self.points_word = points_word  # int32 P (may be memory-mapped)
        self.num_words = len(self.words)
        self.words_per_query = int(max(1, min(int(words_per_query), self.num_words)))
        self.word_sqnorm = np.einsum("ij,ij->i", self.words, self.words).astype(np.float32)
        self._gram = np.empty((max_queries, self.num_words), dtype=np.float32)
        self.query_words = np.empty((max_queries, self.words_per_query), dtype=np.int32)
        self._assigned = np.empty((max_queries, self.words.shape[1]), dtype=np.float32)  # the query last assigned
        self._assigned_count = -1
        self._place_word = np.empty(capacity, dtype=np.int32)
        self.word_start = np.empty(self.num_words + 1, dtype=np.int64)
        self.order = np.empty(capacity, dtype=np.int64)
        self.search = WordSearch(self.num_words, max_queries * self.words_per_query, capacity)  # a place's word search

    def assign(self, query_f32: np.ndarray) -> np.ndarray:
        """The query's nearest words (Q x words_per_query); computed once for a frame's query
        (the places of one frame share it: the same descriptors are recognised and reused)."""
        count = len(query_f32)
        if count != self._assigned_count or not np.array_equal(self._assigned[:count], query_f32):
            pool = second_core() if count >= SPLIT_MIN_QUERIES else None
            if pool is None:
                self._assign_rows(query_f32, 0, count)
            else:  # the first half on the second core (the product and the choice release the GIL)
                pending = pool.submit(self._assign_rows, query_f32, 0, count // 2)
                self._assign_rows(query_f32, count // 2, count)
                pending.result()
            self._assigned[:count] = query_f32
            self._assigned_count = count
        return self.query_words[:count]

    def _assign_rows(self, query_f32: np.ndarray, start: int, stop: int) -> None:
        gram = self._gram[start:stop]
        np.matmul(query_f32[start:stop], self.words.T, out=gram)
        _nearest_words(gram, self.word_sqnorm, self.words_per_query, self.query_words[start:stop])

    def sort_place(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(order, word_start)``: the place's points (indices into ``points``) word by word."""
        count = len(points)
        place_word = self._place_word[:count]
        np.take(self.points_word, points, out=place_word, mode="clip")
        order = self.order[:count]
        _bucket_by_word(place_word, self.num_words, self.word_start, order)
        return order, self.word_start

    def warm_up(self, dim: int) -> None:
        """Compile (or load from the cache) the kernels now."""
        query = np.zeros((1, dim), dtype=np.float32)
        self.assign(query)
        self._assigned_count = -1
        order, start = self.sort_place(np.zeros(1, dtype=np.int32) if len(self.points_word) else np.zeros(0, dtype=np.int32))
        best, index, column_min = np.empty(1, np.float32), np.empty(1, np.int32), np.empty(len(order), np.float32)
        for dtype in (np.float32, np.uint8):  # a float map's rows, and SIFT's as stored (read as they are)
            place = np.zeros((max(len(order), 1), dim), dtype)
            self.search(query, self.query_words[:1], place, start, best, best.copy(), index, column_min)
