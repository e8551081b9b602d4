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
(:func:`hierloc.bench.direct_freak.hamming_two_nearest`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

FLANN_INDEX_LSH = 6
NO_NEIGHBOUR = 1 << 30  # the distance reported when a query has no (second) candidate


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

    Returns ``(index, best, second)`` as :func:`~hierloc.bench.direct_freak.hamming_two_nearest`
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
        from .direct_freak import hamming_two_nearest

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
