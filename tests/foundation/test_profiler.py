import tracemalloc

import numpy as np
import pytest

from hierloc.profiler import STAGES, Profiler, percentiles


def test_stage_keys():
    assert STAGES == ("network", "global_search", "features", "clustering", "matching", "pnp", "total")


def test_stats_on_fed_times_and_ring_wraps():
    profiler = Profiler(window=10)
    for frame in range(25):  # frames 15..24 remain in the ring
        profiler.begin_frame()
        profiler.add("features", (frame + 1) * 1_000_000)  # (frame + 1) ms
        profiler.add("matching", 2_000_000)
        profiler.add("matching", 1_000_000)  # summed over places
        profiler.add_ms("network", 4.5)
        profiler.end_frame()
    assert profiler.num_frames == 10
    stats = profiler.stats()
    assert set(stats) == set(STAGES)
    features = np.arange(16, 26, dtype=float)
    assert stats["features"]["p50"] == pytest.approx(np.percentile(features, 50))
    assert stats["features"]["p95"] == pytest.approx(np.percentile(features, 95))
    assert stats["features"]["max"] == 25.0
    assert stats["matching"]["p50"] == 3.0
    assert stats["network"]["max"] == 4.5
    assert stats["total"]["p50"] >= 0
    np.testing.assert_allclose(profiler.recent_ms("features", 3), [23, 24, 25])
    assert profiler.frame_ms()["features"] == 25.0


def test_empty_profiler():
    profiler = Profiler(window=4)
    assert profiler.stats()["total"] == {"p50": 0.0, "p95": 0.0, "max": 0.0}
    assert profiler.recent_ms().shape == (0,)
    with pytest.raises(ValueError):
        Profiler(window=0)


def test_stage_context_manager_and_no_allocation_per_frame():
    profiler = Profiler(window=64)

    def frame():
        profiler.begin_frame()
        with profiler.stage("features"):
            pass
        profiler.add("pnp", 10_000)
        profiler.end_frame()

    for _ in range(5):
        frame()
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(200):
        frame()
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
    assert grown < 4096
    assert profiler.stats()["pnp"]["p50"] == pytest.approx(0.01)


def test_percentiles_exact_values_keys_and_empty():
    assert percentiles([1, 2, 3, 4, 5]) == {"p50": 3.0, "p95": 4.8}
    assert percentiles([0.1234567, 0.2], qs=(50, 90), digits=2) == {"p50": 0.16, "p90": 0.19}
    assert percentiles([]) == {"p50": None, "p95": None}
    assert percentiles([], empty=0.0) == {"p50": 0.0, "p95": 0.0}


def test_a_frame_may_start_before_begin_frame_and_its_total_be_amended():
    """A caller's frame (a stream's tracker) starts before the localizer's part of it and ends after it:
    ``begin_frame(started_ns)`` counts from the caller's start, ``amend_total`` sets the frame's whole time."""
    import time

    profiler = Profiler(window=4)
    profiler.begin_frame(time.perf_counter_ns() - 50_000_000)  # began 50 ms ago
    profiler.end_frame()
    assert profiler.frame_ms()["total"] >= 50.0
    profiler.amend_total(70_000_000)
    assert profiler.frame_ms()["total"] == 70.0 and profiler.recent_ms("total", 1).tolist() == [70.0]
    profiler.begin_frame()
    profiler.end_frame()
    assert profiler.frame_ms()["total"] < 50.0  # the next frame starts at its own begin_frame
    np.testing.assert_allclose(profiler.recent_ms("total", 2)[:1], [70.0])
    empty = Profiler(window=2)
    empty.amend_total(5_000_000)  # no frame recorded yet: only the current one
    assert empty.num_frames == 0 and empty.frame_ms()["total"] == 5.0
