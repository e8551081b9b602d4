"""The process's thread policy for a profile: OpenCV's threads (SIFT) and matching's BLAS threads,
and the memory allocator's thresholds (:func:`keep_freed_memory`).

Process-wide state, so a program sets it once (``hierloc serve``, ``replay``, ``evaluate``, the
benchmarks), never a :class:`~hierloc.localize.localizer.Localizer` (several live in one evaluation).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import cv2
from threadpoolctl import threadpool_limits

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: freed memory kept at the heap's top before it goes back to the system, and the size from which a
#: block is mapped on its own (each frame's SIFT pyramids and buffers stay below both)
TRIM_THRESHOLD_BYTES = 128 << 20
MMAP_THRESHOLD_BYTES = 64 << 20


def keep_freed_memory() -> bool:
    """Let glibc keep a frame's freed buffers for the next frame instead of returning them to the
    system: with its default, adaptive thresholds a fresh process gave the heap's top back after
    every frame and faulted it in again on the next one (tum_rpy, tracked frames at 480 px: SIFT
    34.5 ms p50 on a process's first pass over the frames, 20.0 ms once glibc had adapted; 19.4 ms
    from the first pass with these thresholds). At most TRIM_THRESHOLD_BYTES stay free. False where
    the C library is not glibc (nothing is changed)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))


def _network_beside(profile) -> bool:
    return bool(profile.localizer.concurrent) and profile.localizer.prior == "retrieval"


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS tells it, else the count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


_split_lock = threading.Lock()
_split_pool: ThreadPoolExecutor | None = None
_split_decided = False
_background_jobs = 0  # background jobs holding a core now (a stream's retrieval check)


@contextmanager
def holding_a_core():
    """A background job's span (a stream's retrieval check, :mod:`hierloc.stream.lookout`): while one
    runs, :func:`second_core` gives None and a frame's split kernels run on its own core. Split, the
    frame's half waited behind the network for the other core: tum_rpy's tracked frames that searched a
    place beside a check took 5-10 ms to match against 2 (issue 31, docs/LATENCY.md)."""
    global _background_jobs
    with _split_lock:
        _background_jobs += 1
    try:
        yield
    finally:
        with _split_lock:
            _background_jobs -= 1


def second_core() -> ThreadPoolExecutor | None:
    """One worker thread, shared by the process, for the second half of a frame's split kernels (the
    vocabulary's word assignment and search, :mod:`hierloc.localize.match_index`), or None on one usable
    core. Those run after the features, when the network beside them is done and SIFT's threads idle, on
    one core otherwise (issue 31); a split waits for its half, so callers in several threads queue.
    None too while a background job holds a core (:func:`holding_a_core`)."""
    global _split_pool, _split_decided
    if _background_jobs:
        return None
    if not _split_decided:  # the cores counted once, at the first frame (a system call each time otherwise)
        with _split_lock:
            if not _split_decided:
                _split_pool = ThreadPoolExecutor(1, thread_name_prefix="hierloc-split") if usable_cores() >= 2 else None
                _split_decided = True
    return _split_pool


def _forget_split_pool() -> None:
    # a forked child has the pool but not its thread: a submit would wait forever; it makes its own
    global _split_pool, _split_decided
    _split_pool, _split_decided = None, False


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_split_pool)


def configure_threads(profile, stream: bool = False) -> dict:
    """Apply ``features.threads`` and ``matching.blas_threads`` (0 = auto). Beside the retrieval
    network SIFT gets every usable core and the network its own one thread (``retrieval.threads``):
    the OS shares the cores while both run, and SIFT has them all once the network is done (quiet
    2-core x86, ``hierloc-bench concurrency``, tum_rpy, 120 frames: front p50 35.7 ms against 48.9 ms
    with one SIFT thread, docs/DECISIONS.md). BLAS keeps one thread beside the network: OpenBLAS's
    idle workers spin after each product and took the next frame's cores otherwise. ``stream``: the process tracks a camera stream
    (:mod:`hierloc.stream.tracking`), where most frames run no network beside the features: OpenCV gets
    ``stream.tracking_threads`` (unless ``features.threads`` says otherwise), once for the process,
    never changed per frame. The allocator keeps freed buffers too (:func:`keep_freed_memory`).
    Returns what was set (0: left as it was)."""
    allocator = keep_freed_memory()
    opencv = int(profile.features.threads)
    if opencv == 0 and stream and int(profile.stream.tracking_threads):
        opencv = int(profile.stream.tracking_threads)
    elif opencv == 0 and _network_beside(profile):
        opencv = usable_cores()
    if opencv:
        cv2.setNumThreads(opencv)
    blas = int(profile.matching.blas_threads)
    if blas == 0 and _network_beside(profile):
        blas = 1
    if blas:
        threadpool_limits(blas, user_api="blas")
    return {"opencv": opencv, "blas": blas, "allocator": allocator}
