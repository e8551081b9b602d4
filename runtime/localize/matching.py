"""Local 2D-3D matching: query descriptors against the descriptors of one place's points.

Nearest neighbour in L2 with Lowe's ratio test (``d1 < ratio * d2``), into buffers allocated once
for ``matching.max_place_points`` points and ``features.max_keypoints`` queries. Any descriptor
dimension and dtype: SIFT (uint8 x 128) or XFeat (unit vectors, float16 x 64 in the map, float32
for the query); both are compared as float32 in L2 (for unit vectors, the ratio test on
``sqrt(2 - 2 cos)``). The same holds for the mutual check (``matching.rule``) and for matching
against every observation (``matching.descriptors: observations``): the map's
``keyframe_obs_descriptor`` has the dtype and dim of its ``points_descriptor``.

How the paper's approximation factor ε (``matching.epsilon``) maps to what runs
-------------------------------------------------------------------------------------
The paper (Table 5) trades accuracy for speed with an approximate k-d tree search of factor ε
(0.5, 3, 9). Measured on this project's target CPU, exact search via BLAS beats every tree
below a few thousand points, and OpenCV's *single* k-d tree with ``eps`` is slower than exact
below 100k points (2,000 queries, 2 threads: 254 / 715 / 1,893 ms at 5k / 20k / 100k points,
against 15 / 85 / 534 ms exact; 4 randomized trees with 64 checks: 33 / 43 / 91 ms). So:

* **exact** (float32 BLAS ``Q @ P.T`` in blocks of ``CHUNK`` points, then numpy's row argmin/min)
  whenever ``ε == 0`` or the place has at most ``matching.exact_points_per_check x checks(ε)``
  points (100 x: 2,600 points at ε=9, 6,400 at ε=3, 17,100 at ε=0.5), where exact search was
  measured faster than the tree for that ε (table below). Results are exactly brute force
  (ties aside), and exact search trivially meets any (1 + ε) bound.
* **approximate** otherwise: FLANN with ``matching.flann_trees`` randomized k-d trees built on
  the place's points, searched with ``checks = clip(round(flann_checks_base / (1 + ε)), 16, 1024)``
  leaves and FLANN's own ``eps = ε``. FLANN applies ``eps`` to *squared* distances: a branch is
  skipped when ``(1 + ε) * mindist² > worst²``, i.e. a distance factor of ``sqrt(1 + ε)``. With
  the defaults (base 256): ε=0.5 -> 171 checks, ε=3 -> 64, ε=9 -> 26.
* **the mutual check** (``matching.rule: mutual``) on the approximate path: the forward search
  (query -> nearest point, ratio test) is FLANN's; the reverse check, "is this query the point's
  nearest query", is exact but computed only for the forward matches' points (at most Q rows:
  a (matches x Q) BLAS product, ~Q x Q x dim, whatever the place's size), where the exact path's
  reverse pass needs every point against every query. So only the forward search is approximate.

Larger ε is therefore faster and less exact, ε=0 is exact, as in the paper; only the
approximate path allocates (inside OpenCV: the trees and their small Qx2 outputs).

Where the time goes on the approximate path: building the trees on the place's points (every
frame: places change) does not depend on ε, searching does. With 4 trees the build dominates
at 20k-40k points and ε=9 is barely cheaper than ε=0.5; with 1 tree ε=9 costs ~0.6x ε=0.5
(README "Matching and ε" has the numbers, ``hierloc-bench scale`` measures them).

Measured earlier (ratio test only, 4 trees; 2 shared cores, busy machine, so +-30 %; 2,000 SIFT
queries of a herzjesu query image against SIFT of the herzjesu map images; FLANN time includes
building the trees; "agree" is the share of exact ratio-test matches the approximate search
returns identically)::

    points   exact    ε=0.5 (171 checks)   ε=3 (64)          ε=9 (26)
    2,000    26 ms     83 ms, agree 1.00    37 ms, 0.99       22 ms, 0.98
    5,000    54 ms    104 ms, 1.00          57 ms, 0.99       36 ms, 0.98
    10,000  128 ms    147 ms, 1.00          88 ms, 0.98       59 ms, 0.97
    20,000  211 ms    371 ms, 1.00         237 ms, 0.98      147 ms, 0.96
    40,000  702 ms    610 ms, 0.99         403 ms, 0.98      284 ms, 0.96

The crossovers are near 2k (ε=9), 5k (ε=3) and 30k (ε=0.5) points, i.e. 80-175 points per
FLANN check, hence ``exact_points_per_check = 100``. With it, a smaller ε is never faster
than a larger one, as in the paper.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import cv2
import numpy as np

from ..config import MatchingConfig
from ..numba_setup import njit
from .match_index import WordIndex

CHUNK = 4096  # points per BLAS block: Q x CHUNK float32 (32 MB at Q = 2000) stays in memory
FLANN_INDEX_KDTREE = 1


def _gram_size(max_queries: int, points: int, mutual: bool) -> int:
    """Floats of the product buffer: Q x CHUNK point blocks (exact path) and, for the mutual check
    after FLANN, (forward matches <= Q) x Q."""
    return max_queries * max(min(CHUNK, points), max_queries if mutual else 0)


def flann_checks(epsilon: float, base: int) -> int:
    """FLANN ``checks`` for the approximate path (see the module docstring)."""
    return int(np.clip(round(base / (1.0 + epsilon)), 16, 1024))


@njit(cache=True, nogil=True)
def _merge_top2(block_min1, block_arg1, block_min2, offset, best1, best2, index1):
    """Fold one block's two smallest values per query into the running two smallest."""
    for i in range(best1.shape[0]):
        m1 = block_min1[i]
        if m1 < best1[i]:
            best2[i] = min(best1[i], block_min2[i])
            best1[i] = m1
            index1[i] = offset + block_arg1[i]
        else:
            best2[i] = min(best2[i], m1)


@njit(cache=True, nogil=True)
def _ratio_select(query_sqnorm, best1, best2, index1, ratio_sq, num_points, column_min, mutual, out_query, out_point, out_dist, out_ratio):
    """Keep the matches passing the ratio test (and, with ``mutual``, whose point has no closer
    query: ``column_min`` holds each point's smallest squared distance to any query); returns
    how many were written. ``out_ratio``: d1 / d2, the match quality PROSAC sorts by."""
    n = 0
    for i in range(best1.shape[0]):
        if index1[i] < 0:
            continue
        d1 = max(best1[i] + query_sqnorm[i], 0.0)
        ratio = 0.0
        if num_points > 1:
            d2 = max(best2[i] + query_sqnorm[i], 0.0)
            if not d1 < ratio_sq * d2:
                continue
            ratio = np.sqrt(d1 / d2) if d2 > 0 else 0.0
        if mutual and best1[i] + query_sqnorm[i] > column_min[index1[i]]:
            continue
        out_query[n] = i
        out_point[n] = index1[i]
        out_dist[n] = np.sqrt(d1)
        out_ratio[n] = ratio
        n += 1
    return n


@njit(cache=True, nogil=True)
def _keep_mutual(gram, row_min, count, out_query, out_point, out_dist, out_ratio):
    """Compact the first ``count`` matches to those whose query is its point's nearest query:
    row ``r`` of ``gram`` holds match r's point against every query (up to a per-row constant,
    which leaves the row's argmin unchanged); ties pass, as in the exact path."""
    n = 0
    for r in range(count):
        if gram[r, out_query[r]] <= row_min[r]:
            out_query[n] = out_query[r]
            out_point[n] = out_point[r]
            out_dist[n] = out_dist[r]
            out_ratio[n] = out_ratio[r]
            n += 1
    return n


@njit(cache=True, nogil=True)
def _dedupe_pairs(query, point, ratio, order, keep):
    """``order`` sorts the matches by (query, point, ratio): keep the first of each pair."""
    n = 0
    last_q = -1
    last_p = -1
    for k in range(order.shape[0]):
        i = order[k]
        if query[i] != last_q or point[i] != last_p:
            keep[n] = i
            n += 1
            last_q = query[i]
            last_p = point[i]
    return n


@njit(cache=True, nogil=True)
def _sqnorm_u8(descriptors, out):
    for i in range(descriptors.shape[0]):
        s = 0.0
        for k in range(descriptors.shape[1]):
            v = float(descriptors[i, k])
            s += v * v
        out[i] = s


class Matches(NamedTuple):
    """2D-3D matches of a query against a place: views into the matcher's buffers, valid until
    its next call."""

    query: np.ndarray  # query keypoint index
    point: np.ndarray  # global map point index
    distance: np.ndarray
    ratio: np.ndarray  # quality, smaller is better (d1/d2; PROSAC's order)

    def __len__(self) -> int:  # the number of matches, not of fields
        return len(self.query)


class PlaceMatcher(Protocol):
    """What the localizer matches a place with: :class:`Matcher`, or a baseline's (FREAK)."""

    def match(self, query_descriptors: np.ndarray, place, epsilon: float) -> Matches: ...

    def warm_up(self) -> None: ...


class Matcher:
    """Ratio-test matcher for one map, with buffers sized from the profile."""

    def __init__(self, map, matching_config, max_queries: int, max_frames: int = 32):
        self.config = matching_config
        self.descriptors = map.points_descriptor  # SIFT uint8 P x 128, XFeat float16 P x 64 (may be memory-mapped)
        self.max_queries = int(max_queries)
        self.max_points = int(matching_config.max_place_points)
        self.exact_points_per_check = int(matching_config.exact_points_per_check)
        dim = self.descriptors.shape[1]
        capacity = max(1, min(self.max_points, len(self.descriptors)))
        self._place_stored = np.empty((capacity, dim), dtype=self.descriptors.dtype)  # the map's dtype (observations share it)
        self._place_f32 = np.empty((capacity, dim), dtype=np.float32)
        self._place_sqnorm = np.empty(capacity, dtype=np.float32)
        self.mutual = getattr(matching_config, "rule", "ratio") == "mutual"
        self._query_f32 = np.empty((self.max_queries, dim), dtype=np.float32)
        self._query_sqnorm = np.empty(self.max_queries, dtype=np.float32)
        self._gram = np.empty(_gram_size(self.max_queries, capacity, self.mutual), dtype=np.float32)
        # The mutual check after FLANN: the forward matches' points (<= Q rows) against every query.
        self._candidate_f32 = np.empty((self.max_queries, dim), dtype=np.float32)
        self._row_min = np.empty(self.max_queries, dtype=np.float32)
        self._row_offset = np.arange(self.max_queries, dtype=np.int64)
        self._flat_index = np.empty(self.max_queries, dtype=np.int64)
        self._block_arg1 = np.empty(self.max_queries, dtype=np.int64)
        self._block_min1 = np.empty(self.max_queries, dtype=np.float32)
        self._block_min2 = np.empty(self.max_queries, dtype=np.float32)
        self._best1 = np.empty(self.max_queries, dtype=np.float32)
        self._best2 = np.empty(self.max_queries, dtype=np.float32)
        self._index1 = np.empty(self.max_queries, dtype=np.int32)
        self.match_query = np.empty(self.max_queries, dtype=np.int32)
        self._match_local = np.empty(self.max_queries, dtype=np.int32)  # index into the place
        self.match_point = np.empty(self.max_queries, dtype=np.int32)  # global point index
        self.match_distance = np.empty(self.max_queries, dtype=np.float32)
        self.match_ratio = np.empty(self.max_queries, dtype=np.float32)
        self._column_min = np.empty(capacity, dtype=np.float32)
        # Per-observation matching (matching.descriptors: observations): one block per prior
        # keyframe, matches of all of them pooled, up to max_frames x max_queries.
        arrays = getattr(map, "arrays", None) or {}
        self.observation_descriptors = arrays.get("keyframe_obs_descriptor")
        self._obs_indptr = arrays.get("keyframe_obs_indptr")
        self._obs_point = arrays.get("keyframe_obs_point")
        self.max_frames = int(max_frames)
        # A multi-scale XFeat map (points_descriptor_scaled): the query is matched against each
        # scale's table in turn and the matches pooled, a (query, point) pair once with its best ratio.
        scaled = arrays.get("points_descriptor_scaled")
        self.tables = [self.descriptors] + ([] if scaled is None else list(scaled))
        pooled = self.max_queries * max(self.max_frames if self.observation_descriptors is not None else 0, len(self.tables))
        self.pool_query = np.empty(pooled, dtype=np.int32)
        self.pool_point = np.empty(pooled, dtype=np.int32)
        self.pool_distance = np.empty(pooled, dtype=np.float32)
        self.pool_ratio = np.empty(pooled, dtype=np.float32)
        self._pool_keep = np.empty(pooled, dtype=np.int64)
        self._kept_query = np.empty(pooled, dtype=np.int32)  # the deduplicated pool (_dedupe_pool)
        self._kept_point = np.empty(pooled, dtype=np.int32)
        self._kept_distance = np.empty(pooled, dtype=np.float32)
        self._kept_ratio = np.empty(pooled, dtype=np.float32)
        if self.observation_descriptors is not None and len(self._obs_indptr) > 1:
            widest = int(np.diff(self._obs_indptr).max())
            if widest > capacity:
                self._place_stored = np.empty((widest, dim), dtype=self.descriptors.dtype)
                self._place_f32 = np.empty((widest, dim), dtype=np.float32)
                self._place_sqnorm = np.empty(widest, dtype=np.float32)
                self._column_min = np.empty(widest, dtype=np.float32)
                self._gram = np.empty(_gram_size(self.max_queries, widest, self.mutual), dtype=np.float32)
        # The map's vocabulary (hierloc.localize.match_index): places of index_min_points or more are matched
        # through its inverted lists when epsilon > 0; a map without it matches exactly.
        self.index = None
        words, points_word = arrays.get("match_words"), arrays.get("points_word")
        self.index_min_points = int(getattr(matching_config, "index_min_points", 0))
        words_per_query = int(getattr(matching_config, "index_words", 0))
        if words is not None and points_word is not None and len(words) and words_per_query > 0 and len(self.tables) == 1:
            self.index = WordIndex(words, points_word, words_per_query, self.max_queries, len(self._place_stored))
        self._sorted_points = np.empty(len(self._place_stored), dtype=np.int32)
        self.last_method = ""
        self.last_truncated = False
        self.last_ratio = self.match_ratio[:0]  # the last call's d1/d2 per match (PROSAC's order)

    def exact_limit(self, epsilon: float) -> int:
        """Largest place matched exactly at this ε (exact search is the faster one up to it)."""
        if epsilon == 0.0:
            return self.max_points
        return self.exact_points_per_check * flann_checks(epsilon, self.config.flann_checks_base)

    def warm_up(self) -> None:
        """Compile (or load from cache) the numba kernels now, not on the first frame."""
        if len(self.descriptors):
            query = np.zeros((2, self.descriptors.shape[1]), dtype=np.float32 if self.descriptors.dtype.kind == "f" else np.uint8)
            self(query, np.arange(min(2, len(self.descriptors)), dtype=np.int32), 0.0)
            if self.mutual and self.max_queries:  # the FLANN path's reverse check (its kernel, on nothing)
                gram = self._gram[:1].reshape(1, 1)
                _keep_mutual(gram, self._row_min[:1], 0, self.match_query, self._match_local, self.match_distance, self.match_ratio)
            if self.observation_descriptors is not None:
                self.match_frames(query, np.zeros(1, dtype=np.int32))
            if self.index is not None:
                self.index.warm_up(self.descriptors.shape[1])

    def assign_words(self, query_descriptors: np.ndarray) -> None:
        """The query's words in the map's vocabulary, now (kept for the frame: its places and the re-rank
        find them assigned); nothing without a vocabulary."""
        num_queries = min(len(query_descriptors), self.max_queries)
        if self.index is None or num_queries == 0:
            return
        query_f32 = self._query_f32[:num_queries]
        query_f32[...] = query_descriptors[:num_queries]
        self.index.assign(query_f32)

    def match(self, query_descriptors: np.ndarray, place, epsilon: float) -> Matches:
        """:class:`PlaceMatcher`: the query against ``place`` (its points' descriptors, or with
        ``matching.descriptors: observations`` every observation of its keyframes)."""
        if self.config.descriptors == "observations":
            return Matches(*self.match_frames(query_descriptors, place.prior_frames))
        query, point, distance = self(query_descriptors, place.point_indices, epsilon)
        return Matches(query, point, distance, self.last_ratio)

    def __call__(self, query_descriptors: np.ndarray, point_indices: np.ndarray, epsilon: float | None = None):
        """Match; returns ``(query_index, point_index, distance)`` views of length = matches
        (``last_ratio``: their d1/d2).

        ``point_indices`` are global map point indices (a place's points); the returned point
        indices are global too. The views are overwritten by the next call. With several scale
        tables (a multi-scale XFeat map), each is matched in turn (the ratio test and mutual check
        within one table, where each point appears once) and the matches pooled: a query keypoint
        may match a point at one scale and another point at another, as in per-observation matching.
        """
        if len(self.tables) == 1:
            count = self._match_table(self.descriptors, query_descriptors, point_indices, epsilon)
            self.last_ratio = self.match_ratio[:count]
            return self.match_query[:count], self.match_point[:count], self.match_distance[:count]
        total = 0
        methods = []
        for table in self.tables:
            count = self._match_table(table, query_descriptors, point_indices, epsilon)
            methods.append(self.last_method)
            end = total + count
            self.pool_query[total:end] = self.match_query[:count]
            self.pool_point[total:end] = self.match_point[:count]
            self.pool_distance[total:end] = self.match_distance[:count]
            self.pool_ratio[total:end] = self.match_ratio[:count]
            total = end
        self.last_method = "+".join(methods)
        q, p, d, self.last_ratio = self._dedupe_pool(total)
        return q, p, d

    def _match_table(self, table, query_descriptors, point_indices, epsilon) -> int:
        """One descriptor table (P rows) against the query into the match buffers; the count."""
        epsilon = self.config.epsilon if epsilon is None else float(epsilon)
        query = query_descriptors
        if query.ndim != 2 or (len(query) and query.shape[1] != self.descriptors.shape[1]):
            raise ValueError(f"query descriptors must be N x {self.descriptors.shape[1]}, got shape {query.shape}")
        num_queries = min(len(query), self.max_queries)
        num_points = len(point_indices)
        self.last_truncated = num_points > self.max_points or len(query) > self.max_queries
        # Points come ordered by the rank of the prior frame that saw them first, so truncating
        # keeps those of the best-ranked frames.
        num_points = min(num_points, self.max_points)
        if num_queries == 0 or num_points == 0:
            self.last_method = "empty"
            return 0
        points = point_indices[:num_points]
        query_f32 = self._query_f32[:num_queries]
        query_f32[...] = query[:num_queries]
        if self.index is not None and epsilon != 0.0 and num_points >= max(self.index_min_points, 2) and table is self.descriptors:
            self.last_method = "index"
            count, points = self._indexed(query_f32, table, points)
            np.take(points, self._match_local[:count], out=self.match_point[:count], mode="clip")
            return count
        place_stored = self._place_stored[:num_points]
        # mode="clip": with the default "raise", numpy copies through a hidden temporary as large
        # as `out`; these indices come from the map's own CSR arrays and are in range.
        np.take(table, points, axis=0, out=place_stored, mode="clip")
        place_f32 = self._place_f32[:num_points]
        place_f32[...] = place_stored
        if epsilon == 0.0 or num_points <= max(self.exact_limit(epsilon), 2):  # FLANN: k=2
            self.last_method = "exact"
            count = self._exact(query_f32, place_stored, place_f32, num_points)
        else:
            self.last_method = "flann"
            count = self._flann(query_f32, place_f32, epsilon)
            if self.mutual:
                self.last_method = "flann+reverse"
                count = self._reverse_check(query_f32, place_f32, count)
        # Back from place-local to global point indices.
        np.take(points, self._match_local[:count], out=self.match_point[:count], mode="clip")
        return count

    def match_frames(self, query_descriptors: np.ndarray, frames: np.ndarray):
        """Per-observation matching: the query against each keyframe's observations in turn.

        A track has at most one observation per keyframe, so within one keyframe the ratio test
        compares distinct points (two observations of one point never cancel out); the matches
        of all keyframes are pooled, a (query, point) pair once with its best ratio, so a query
        keypoint may match several points (as in hloc's pose_from_cluster). Exact search only:
        a keyframe holds a few thousand observations, below the measured FLANN crossover.
        Returns ``(query_index, point_index, distance, ratio)`` views, overwritten by the next call.
        """
        if self.observation_descriptors is None:
            raise ValueError(
                "matching.descriptors: observations needs a map with keyframe_obs_descriptor "
                "(built by an older hierloc: rebuild it with `hierloc map build`)"
            )
        query = query_descriptors
        if query.ndim != 2 or (len(query) and query.shape[1] != self.observation_descriptors.shape[1]):
            raise ValueError(f"query descriptors must be N x {self.observation_descriptors.shape[1]}, got shape {query.shape}")
        num_queries = min(len(query), self.max_queries)
        self.last_truncated = len(query) > self.max_queries or len(frames) > self.max_frames
        self.last_method = "observations"
        total = 0
        if num_queries:
            query_f32 = self._query_f32[:num_queries]
            query_f32[...] = query[:num_queries]
            for frame in frames[: self.max_frames]:
                start, stop = int(self._obs_indptr[frame]), int(self._obs_indptr[frame + 1])
                num_obs = stop - start
                if num_obs == 0:
                    continue
                place_stored = self._place_stored[:num_obs]
                place_stored[...] = self.observation_descriptors[start:stop]
                place_f32 = self._place_f32[:num_obs]
                place_f32[...] = place_stored
                count = self._exact(query_f32, place_stored, place_f32, num_obs)
                end = total + count
                self.pool_query[total:end] = self.match_query[:count]
                # observation index (local to the keyframe) -> global point index
                np.take(self._obs_point[start:stop], self._match_local[:count], out=self.pool_point[total:end], mode="clip")
                self.pool_distance[total:end] = self.match_distance[:count]
                self.pool_ratio[total:end] = self.match_ratio[:count]
                total = end
        return self._dedupe_pool(total)

    def _dedupe_pool(self, total: int):
        """The first ``total`` pooled matches, each (query, point) pair once with its best ratio,
        as views ``(query, point, distance, ratio)`` into buffers kept for the next call."""
        q, p, r = self.pool_query[:total], self.pool_point[:total], self.pool_ratio[:total]
        n = _dedupe_pairs(q, p, r, np.lexsort((r, p, q)), self._pool_keep)
        keep = self._pool_keep[:n]
        out = (self._kept_query[:n], self._kept_point[:n], self._kept_distance[:n], self._kept_ratio[:n])
        for source, target in zip((q, p, self.pool_distance[:total], r), out):
            np.take(source, keep, out=target, mode="clip")
        return out

    def _indexed(self, query_f32, table, points):
        """The place through the map's vocabulary (:mod:`hierloc.localize.match_index`): its points sorted by
        word, each query compared with its words' points. Returns (count, the sorted global point
        indices that the place-local match indices refer to)."""
        num_points, num_queries = len(points), len(query_f32)
        order, word_start = self.index.sort_place(points)
        sorted_points = self._sorted_points[:num_points]
        np.take(points, order, out=sorted_points, mode="clip")
        place_stored = self._place_stored[:num_points]
        np.take(table, sorted_points, axis=0, out=place_stored, mode="clip")
        if place_stored.dtype == np.uint8:  # the kernel widens each value as it reads it (the same distances)
            place_f32 = place_stored
        else:
            place_f32 = self._place_f32[:num_points]
            place_f32[...] = place_stored
        query_words = self.index.assign(query_f32)
        best1, best2, index1 = self._best1[:num_queries], self._best2[:num_queries], self._index1[:num_queries]
        column_min = self._column_min[:num_points]
        self.index.search(query_f32, query_words, place_f32, word_start, best1, best2, index1, column_min)
        zeros = self._query_sqnorm[:num_queries]  # the kernel's distances are whole: no |q|^2 to add
        zeros.fill(0.0)
        ratio_sq = np.float32(self.config.ratio) ** 2
        count = _ratio_select(
            zeros,
            best1,
            best2,
            index1,
            ratio_sq,
            num_points,
            column_min,
            self.mutual,
            self.match_query,
            self._match_local,
            self.match_distance,
            self.match_ratio,
        )
        return count, sorted_points

    def _exact(self, query_f32, place_stored, place_f32, num_points) -> int:
        num_queries = len(query_f32)
        sqnorm = self._place_sqnorm[:num_points]
        if place_stored.dtype == np.uint8:
            _sqnorm_u8(place_stored, sqnorm)
        else:
            np.einsum("ij,ij->i", place_f32, place_f32, out=sqnorm)
        best1 = self._best1[:num_queries]
        best2 = self._best2[:num_queries]
        index1 = self._index1[:num_queries]
        best1.fill(np.inf)
        best2.fill(np.inf)
        index1.fill(-1)
        # numpy's SIMD argmin/min over rows beat a scalar numba loop over the block 10x here.
        rows = self._row_offset[:num_queries]
        block_arg1 = self._block_arg1[:num_queries]
        block_min1 = self._block_min1[:num_queries]
        block_min2 = self._block_min2[:num_queries]
        query_sqnorm = self._query_sqnorm[:num_queries]
        np.einsum("ij,ij->i", query_f32, query_f32, out=query_sqnorm)
        mutual = self.mutual
        column_min = self._column_min[:num_points]
        for start in range(0, num_points, CHUNK):
            stop = min(start + CHUNK, num_points)
            width = stop - start
            gram = self._gram[: num_queries * width].reshape(num_queries, width)
            np.matmul(query_f32, place_f32[start:stop].T, out=gram)
            gram *= -2.0
            gram += sqnorm[start:stop]  # |p|^2 - 2 q.p: |q - p|^2 up to the per-query |q|^2
            if mutual:  # the mutual check compares across queries: needs the whole distance
                gram += query_sqnorm[:, None]
                np.min(gram, axis=0, out=column_min[start:stop])
            np.argmin(gram, axis=1, out=block_arg1)
            flat = self._flat_index[:num_queries]
            np.multiply(rows, width, out=flat)
            flat += block_arg1
            flat_gram = gram.reshape(-1)
            np.take(flat_gram, flat, out=block_min1, mode="clip")
            if width > 1:
                np.put(flat_gram, flat, np.inf)
                np.min(gram, axis=1, out=block_min2)
            else:
                block_min2.fill(np.inf)
            _merge_top2(block_min1, block_arg1, block_min2, start, best1, best2, index1)
        ratio_sq = np.float32(self.config.ratio) ** 2
        if mutual:  # the block values already hold |q|^2
            query_sqnorm = self._block_min2[:num_queries]
            query_sqnorm.fill(0.0)
        return _ratio_select(
            query_sqnorm,
            best1,
            best2,
            index1,
            ratio_sq,
            num_points,
            column_min,
            mutual,
            self.match_query,
            self._match_local,
            self.match_distance,
            self.match_ratio,
        )

    def _flann(self, query_f32, place_f32, epsilon) -> int:
        index = cv2.flann_Index(place_f32, dict(algorithm=FLANN_INDEX_KDTREE, trees=self.config.flann_trees))
        checks = flann_checks(epsilon, self.config.flann_checks_base)
        indices, dists_sq = index.knnSearch(query_f32, 2, params=dict(checks=checks, eps=float(epsilon)))
        num_queries = len(query_f32)
        best1 = self._best1[:num_queries]
        best2 = self._best2[:num_queries]
        index1 = self._index1[:num_queries]
        # FLANN returns squared distances; reuse the exact path's selection with |q|^2 = 0.
        best1[...] = dists_sq[:, 0]
        best2[...] = dists_sq[:, 1]
        index1[...] = indices[:, 0]
        zeros = self._query_sqnorm[:num_queries]
        zeros.fill(0.0)
        ratio_sq = np.float32(self.config.ratio) ** 2
        return _ratio_select(
            zeros,
            best1,
            best2,
            index1,
            ratio_sq,
            len(place_f32),
            self._column_min,
            False,
            self.match_query,
            self._match_local,
            self.match_distance,
            self.match_ratio,
        )

    def _reverse_check(self, query_f32, place_f32, count) -> int:
        """The mutual check after the approximate forward search: each match's point against every
        query, exactly (BLAS), so only the forward search is approximate. The exact path's reverse
        pass costs a full Q x P product; this one is (matches <= Q) x Q, independent of the place."""
        if count == 0:
            return 0
        num_queries = len(query_f32)
        candidates = self._candidate_f32[:count]
        np.take(place_f32, self._match_local[:count], axis=0, out=candidates, mode="clip")
        gram = self._gram[: count * num_queries].reshape(count, num_queries)
        np.matmul(candidates, query_f32.T, out=gram)
        gram *= -2.0
        query_sqnorm = self._query_sqnorm[:num_queries]  # zeroed by _flann: recompute
        np.einsum("ij,ij->i", query_f32, query_f32, out=query_sqnorm)
        gram += query_sqnorm  # |q|^2 - 2 q.p: |q - p|^2 up to the row's |p|^2
        row_min = self._row_min[:count]
        np.min(gram, axis=1, out=row_min)
        return _keep_mutual(gram, row_min, count, self.match_query, self._match_local, self.match_distance, self.match_ratio)


def match_descriptors(query_descriptors, point_descriptors, ratio=0.8, epsilon=0.0, exact_points_per_check=100):
    """One-shot matching of two descriptor sets (allocates): returns (query_idx, point_idx, dist)."""
    from types import SimpleNamespace

    point_descriptors = np.asarray(point_descriptors)
    fake_map = SimpleNamespace(points_descriptor=point_descriptors)
    config = MatchingConfig(
        epsilon=epsilon, ratio=ratio, max_place_points=max(len(point_descriptors), 1), exact_points_per_check=exact_points_per_check
    )
    matcher = Matcher(fake_map, config, max(len(query_descriptors), 1))
    q, p, d = matcher(np.asarray(query_descriptors), np.arange(len(point_descriptors), dtype=np.int32))
    return q.copy(), p.copy(), d.copy()
