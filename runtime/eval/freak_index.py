"""An index over the map's FREAK descriptors: the two nearest map points of each query, in Hamming
distance, without scanning every point per query feature.

The paper's Direct+FREAK (maplab) searches an inverted multi-index over FREAK projected to a
low-dimensional real space. This index is OpenCV FLANN's locality-sensitive hashing over the raw
512 bits (``cv2.flann_Index`` with ``algorithm=6``, the index OpenCV documents for binary
descriptors): ``table_number`` hash tables, each keyed by ``key_size`` random bits of the
descriptor, probing every bucket within ``multi_probe_level`` bit flips of the query's key.
Only points that share a (near-)bucket with the query are compared, so a query costs about
``table_number x buckets probed x points per bucket`` distances instead of P. It is approximate:
a neighbour whose sampled bits all differ in every table is missed.

Measured here (2 shared cores, 2026-12-15; queries: the FREAK of 6 herzjesu query images,
~1,700 per frame; points: herzjesu's map, then padded with the other maps' FREAK and byte
rotations of it; "recall": share of the exact scan's ratio-test matches (0.8) that the index
returns with the same nearest point; ms per frame, both searches in the same run)::

    points   exact numba scan (2 threads)   LSH 12x24, probe 1    LSH 8x24, probe 1   LSH 6x12, probe 1
    7,104     49-75 ms                      53 ms, recall 0.967   36 ms, 0.946        203-300 ms, 0.996
    17,104    97 ms                         53 ms, 0.965          45 ms, 0.946        220 ms, 0.996
    47,104   292 ms                         99 ms, 0.973          56 ms, 0.947        438 ms, 0.994

So at the shared datasets' sizes (2-7k points) the index costs what the scan does, and from
~15k points on it is 2-3x faster and grows far slower. ``kind: brute`` keeps the exact scan
(:func:`hamming_two_nearest`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..numba_setup import njit, numba

# Through numba_setup, which must import numba first (it chooses numba's cache folder).
prange = numba.prange

FLANN_INDEX_LSH = 6
NO_NEIGHBOUR = 1 << 30  # the distance reported when a query has no (second) candidate


@njit(inline="always")
def _popcount64(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@njit(parallel=True, cache=True)
def _hamming_two_nearest(queries, points, best_index, best_distance, second_distance):
    """For each query row (uint64 words), the nearest point and the two smallest distances."""
    num_queries, num_words = queries.shape
    num_points = points.shape[0]
    for i in prange(num_queries):
        best = 1 << 30
        second = 1 << 30
        index = -1
        for j in range(num_points):
            distance = 0
            for w in range(num_words):
                distance += _popcount64(queries[i, w] ^ points[j, w])
            if distance < second:
                if distance < best:
                    second = best
                    best = distance
                    index = j
                else:
                    second = distance
        best_index[i] = index
        best_distance[i] = best
        second_distance[i] = second


def hamming_two_nearest(query_descriptors: np.ndarray, point_descriptors: np.ndarray):
    """Brute-force nearest two in Hamming distance: (index int64 Q, best int64 Q, second int64 Q).

    Both inputs are uint8 rows of the same byte count, a multiple of 8. With a single point,
    ``second`` is 2**30 (no second neighbour: every ratio test passes).
    """
    queries = np.ascontiguousarray(query_descriptors, dtype=np.uint8)
    points = np.ascontiguousarray(point_descriptors, dtype=np.uint8)
    if queries.ndim != 2 or points.ndim != 2 or queries.shape[1] != points.shape[1] or queries.shape[1] % 8:
        raise ValueError(
            f"binary descriptors must be two uint8 arrays of the same width (a multiple of 8 bytes), got {queries.shape} and {points.shape}"
        )
    num = len(queries)
    index = np.full(num, -1, dtype=np.int64)
    best = np.full(num, 1 << 30, dtype=np.int64)
    second = np.full(num, 1 << 30, dtype=np.int64)
    if num and len(points):
        _hamming_two_nearest(queries.view(np.uint64), points.view(np.uint64), index, best, second)
    return index, best, second


@dataclass
class FreakIndexConfig:
    kind: str = "lsh"  # "lsh" (FLANN LSH, approximate) or "brute" (exact numba scan)
    # 12 tables x 24-bit keys, 1-bit multi-probe (measured, see the module doc): 0.97 of the
    # exact scan's ratio-test matches. FREAK's bits are correlated, so short keys fill a few
    # buckets with most points: 12-16 bit keys kept recall >= 0.99 but were 2-9x *slower* than
    # the exact scan. Keys above 24 bits make FLANN allocate 2**key_size-bit tables (32: 50 s).
    table_number: int = 12
    key_size: int = 24
    multi_probe_level: int = 1

    def __post_init__(self) -> None:
        if self.kind not in ("lsh", "brute"):
            raise ValueError(f"freak index kind must be 'lsh' or 'brute', got {self.kind!r}")
        if not (1 <= self.table_number <= 64 and 1 <= self.key_size <= 24 and 0 <= self.multi_probe_level <= 3):
            raise ValueError(
                "freak index: table_number in 1..64, key_size in 1..24, multi_probe_level in 0..3, "
                f"got {self.table_number}, {self.key_size}, {self.multi_probe_level}"
            )


class FreakIndex:
    """``FreakIndex(point_descriptors, config).two_nearest(query_descriptors)``.

    Returns ``(index, best, second)`` as :func:`hamming_two_nearest`
    does: int64 arrays of length Q; ``index`` -1 and distances ``NO_NEIGHBOUR`` where the index
    found no candidate (``second`` is ``NO_NEIGHBOUR`` when it found only one).
    """

    def __init__(self, point_descriptors: np.ndarray, config: FreakIndexConfig | None = None):
        self.config = config or FreakIndexConfig()
        points = np.ascontiguousarray(point_descriptors, dtype=np.uint8)
        if points.ndim != 2 or points.shape[1] % 8:
            raise ValueError(f"binary descriptors must be a uint8 P x B array (B a multiple of 8), got {points.shape}")
        self._points = points
        self._flann = None
        if self.config.kind == "lsh" and len(points) >= 2:
            self._flann = cv2.flann_Index(
                points,
                {
                    "algorithm": FLANN_INDEX_LSH,
                    "table_number": int(self.config.table_number),
                    "key_size": int(self.config.key_size),
                    "multi_probe_level": int(self.config.multi_probe_level),
                },
            )

    def __len__(self) -> int:
        return len(self._points)

    def two_nearest(self, query_descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        queries = np.ascontiguousarray(query_descriptors, dtype=np.uint8)
        if queries.ndim != 2 or queries.shape[1] != self._points.shape[1]:
            raise ValueError(f"query descriptors must be Q x {self._points.shape[1]} uint8, got {queries.shape}")
        if self._flann is None or len(queries) == 0:
            return hamming_two_nearest(queries, self._points)
        # checks is ignored by LSH (it probes every bucket of its multi-probe set), but required.
        index, distance = self._flann.knnSearch(queries, 2, params={"checks": 32})
        index = index.astype(np.int64)
        distance = distance.astype(np.int64)
        bits = self._points.shape[1] * 8
        missing = (index < 0) | (index >= len(self._points)) | (distance > bits) | (distance < 0)
        index[missing] = -1
        distance[missing] = NO_NEIGHBOUR
        # FLANN returns them sorted; with only one candidate the second slot is the missing one.
        return index[:, 0].copy(), distance[:, 0].copy(), distance[:, 1].copy()
