"""The process's thread policy (hierloc.threads): the split kernels' one shared worker."""

from __future__ import annotations

import os

import pytest

from hierloc import threads


def test_the_split_worker_is_one_per_process_and_a_forked_child_makes_its_own(monkeypatch):
    monkeypatch.setattr(threads, "usable_cores", lambda: 1)
    assert threads.second_core() is None  # one core: nothing to split over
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
