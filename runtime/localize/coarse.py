"""The global search's first stage on a large map (``retrieval.exhaustive_max_keyframes`` keyframes and
more): each keyframe's first ``retrieval.coarse_dim`` PCA dims as int8 codes, one scale per dim.

The coarse pass only shortlists (``retrieval.shortlist`` keyframes, then scored in full float32), and
at 100,000 keyframes it read 25.6 MB of float32 a query a source (memory-bound: 1.1 ms with numpy's
einsum here); the codes are a quarter of that (0.26 ms, a numba loop). On random unit rows their
shortlist of 1,000 kept 99.1 % of the float32 coarse pass's.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: the largest code: a dim's largest magnitude in the database maps to it
CODE_MAX = 127


@njit(cache=True, nogil=True, fastmath=True)
def _coarse_scores(codes, weights, out):
    rows, dims = codes.shape
    for i in range(rows):
        total = np.float32(0.0)
        for j in range(dims):
            total += weights[j] * np.float32(codes[i, j])
        out[i] = total


class CoarseCodes:
    """``scores(query, out)``: the inner product of ``query[:dims]`` with each row's codes (float32,
    within half a code step a dim of the float32 product: ``error_bound(query)``)."""

    def __init__(self, coarse: np.ndarray):
        coarse = np.asarray(coarse, dtype=np.float32)
        self.dims = coarse.shape[1]
        largest = np.abs(coarse).max(axis=0) if len(coarse) else np.zeros(self.dims, np.float32)
        # a dim that is zero everywhere keeps a unit scale (its codes are all zero either way)
        self.scale = np.where(largest > 0, largest / CODE_MAX, 1.0).astype(np.float32)
        self.codes = np.ascontiguousarray(np.clip(np.rint(coarse / self.scale), -CODE_MAX, CODE_MAX).astype(np.int8))
        self._weights = np.empty(self.dims, np.float32)

    def __len__(self) -> int:
        return len(self.codes)

    def scores(self, query: np.ndarray, out: np.ndarray) -> np.ndarray:
        np.multiply(np.asarray(query[: self.dims], np.float32), self.scale, out=self._weights)
        _coarse_scores(self.codes, self._weights, out[: len(self.codes)])
        return out[: len(self.codes)]

    def error_bound(self, query: np.ndarray) -> float:
        """The largest difference from the float32 coarse product a row can have (rounding to codes)."""
        return float(0.5 * np.abs(np.asarray(query[: self.dims], np.float64) * self.scale).sum())

    def warm_up(self) -> None:
        """Compile (or load from the cache) the kernel now, not on the first frame."""
        self.scores(np.zeros(self.dims, np.float32), np.empty(len(self.codes), np.float32))
