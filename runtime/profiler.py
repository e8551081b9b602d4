"""Per-stage wall time of the localizer, in a fixed-size ring buffer.

Stages (milliseconds in reports): ``network`` and ``global_search`` (retrieval), ``features`` (local features: SIFT or XFeat;
a stream's flow frame: its optical flow, :mod:`hierloc.stream.flow`),
``clustering``, ``matching`` and ``pnp`` (summed over the places tried), ``total``.
Times are ``time.perf_counter_ns`` differences written into one preallocated int64 array of
``window x stages``; recording a frame allocates nothing. Statistics are computed on demand.
"""

from __future__ import annotations

import time

import numpy as np

STAGES = ("network", "global_search", "features", "clustering", "matching", "pnp", "total")
STAGE_INDEX = {name: i for i, name in enumerate(STAGES)}


def percentiles(values, qs=(50, 95), digits: int = 3, empty: float | None = None) -> dict[str, float | None]:
    """``{"p50": ..., "p95": ...}`` (one key ``p<q>`` per q) of a 1-D sequence, rounded to
    ``digits``; every value is ``empty`` when there are no values. The one percentile helper of
    the profiler, the replay report and the benches."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        return {f"p{q:g}": empty for q in qs}
    return {f"p{q:g}": round(float(v), digits) for q, v in zip(qs, np.percentile(values, qs))}


class Stage:
    """``with profiler.stage("features"): ...`` adds the block's wall time to that stage."""

    __slots__ = ("_profiler", "_index", "_start")

    def __init__(self, profiler: Profiler, stage: str):
        self._profiler = profiler
        self._index = STAGE_INDEX[stage]
        self._start = 0

    def __enter__(self) -> "Stage":
        self._start = time.perf_counter_ns()
        return self

    def __exit__(self, *exc) -> None:
        self._profiler._current[self._index] += time.perf_counter_ns() - self._start


class Profiler:
    def __init__(self, window: int = 512):
        if window <= 0:
            raise ValueError("profiler window must be > 0")
        self.window = int(window)
        self._ns = np.zeros((self.window, len(STAGES)), dtype=np.int64)
        self._current = np.zeros(len(STAGES), dtype=np.int64)
        self._frames = 0  # frames recorded since start (the ring holds the last `window`)
        self._started = 0

    # --- recording (no allocation) ------------------------------------------------------
    def begin_frame(self, started_ns: int | None = None) -> None:
        """Open a frame, started now or at ``started_ns`` (``time.perf_counter_ns``: a caller's work before)."""
        self._current[:] = 0
        self._started = time.perf_counter_ns() if started_ns is None else int(started_ns)

    def amend_total(self, total_ns: int) -> None:
        """The frame just recorded took ``total_ns`` in all (its caller's work after :meth:`end_frame` too)."""
        self._current[STAGE_INDEX["total"]] = total_ns
        if self._frames:
            self._ns[(self._frames - 1) % self.window, STAGE_INDEX["total"]] = total_ns

    def add(self, stage: str, nanoseconds: int) -> None:
        self._current[STAGE_INDEX[stage]] += nanoseconds

    def add_ms(self, stage: str, milliseconds: float) -> None:
        """For times measured elsewhere (e.g. the retrieval module's own timings)."""
        self._current[STAGE_INDEX[stage]] += int(milliseconds * 1e6)

    def end_frame(self) -> None:
        """Close the frame: ``total`` is the wall time since :meth:`begin_frame`."""
        self._current[STAGE_INDEX["total"]] = time.perf_counter_ns() - self._started
        self._ns[self._frames % self.window] = self._current
        self._frames += 1

    def stage(self, stage: str) -> Stage:
        """``with profiler.stage("features"): ...`` adds the block's wall time to that stage."""
        return Stage(self, stage)

    def frame_ms(self) -> dict[str, float]:
        """The frame just recorded (or in progress), in milliseconds per stage."""
        return {name: float(self._current[i]) / 1e6 for i, name in enumerate(STAGES)}

    # --- statistics (allocate; call from reports, not per frame) -------------------------
    @property
    def num_frames(self) -> int:
        return min(self._frames, self.window)

    def recent_ms(self, stage: str = "total", count: int | None = None) -> np.ndarray:
        """The last ``count`` frames' times for one stage, oldest first, in milliseconds."""
        n = self.num_frames if count is None else min(int(count), self.num_frames)
        if n == 0:
            return np.zeros(0)
        end = self._frames
        rows = np.arange(end - n, end) % self.window
        return self._ns[rows, STAGE_INDEX[stage]] / 1e6

    def stats(self) -> dict[str, dict[str, float]]:
        """``{stage: {"p50", "p95", "max"}}`` in milliseconds over the frames in the window."""
        values = self._ns[: self.num_frames] / 1e6
        return {
            name: percentiles(values[:, i], empty=0.0) | {"max": round(float(values[:, i].max()), 3) if len(values) else 0.0}
            for i, name in enumerate(STAGES)
        }

    def reset(self) -> None:
        self._ns[:] = 0
        self._frames = 0
