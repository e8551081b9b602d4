"""hierloc.threads: the allocator's thresholds and the split kernels' one shared worker (the thread policy
is tested in test_localizer.py)."""

import ctypes
import os
import platform

import pytest

from hierloc import threads


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_keep_freed_memory_sets_glibc_thresholds():
    assert threads.keep_freed_memory() is True


def test_keep_freed_memory_changes_nothing_without_mallopt(monkeypatch):
    class NoMallopt:
        def __init__(self, *_):
            pass

        def __getattr__(self, name):
            raise AttributeError(name)  # a C library that is not glibc (musl has no mallopt symbol here)

    monkeypatch.setattr(ctypes, "CDLL", NoMallopt)
    assert threads.keep_freed_memory() is False


def test_the_split_worker_is_one_per_process_and_a_forked_child_makes_its_own(monkeypatch):
    # the cores are counted once a process: each case from an undecided process (monkeypatch restores it)
    monkeypatch.setattr(threads, "_split_pool", None)
    monkeypatch.setattr(threads, "_split_decided", False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 1)
    assert threads.second_core() is None  # one core: nothing to split over
    monkeypatch.setattr(threads, "_split_decided", False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 2)
    pool = threads.second_core()
    assert pool is threads.second_core() and pool.submit(lambda: 7).result(timeout=5) == 7
    if not hasattr(os, "fork"):
        pytest.skip("no fork here")
    reader, writer = os.pipe()
    child = os.fork()
    if child == 0:  # the child inherits the pool object, not its thread: it must not wait on it
        try:
            own = threads.second_core()
            ok = own is not pool and own.submit(lambda: 8).result(timeout=5) == 8
            os.write(writer, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.close(writer)
    answer = os.read(reader, 1)
    os.waitpid(child, 0)
    assert answer == b"1"


def test_no_split_while_a_background_job_holds_a_core(monkeypatch):
    """Issue 31: a frame's split half waited behind a stream's retrieval check for the other core; while
    a job holds one, the split kernels get no pool, and get it back once every such job has ended."""
    monkeypatch.setattr(threads, "_split_pool", None)
    monkeypatch.setattr(threads, "_split_decided", False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 2)
    pool = threads.second_core()
    assert pool is not None
    with threads.holding_a_core():
        assert threads.second_core() is None
        with threads.holding_a_core():  # two streams' checks at once
            assert threads.second_core() is None
        assert threads.second_core() is None  # one still runs
    assert threads.second_core() is pool
    with pytest.raises(RuntimeError):
        with threads.holding_a_core():
            raise RuntimeError("a check that failed")
    assert threads.second_core() is pool  # a failed job gives its core back
