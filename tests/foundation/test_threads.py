"""hierloc.threads: the allocator's thresholds (the thread policy is tested in test_localizer.py)."""

import ctypes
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
