"""The process's thread policy for a profile: OpenCV's threads (SIFT) and matching's BLAS threads.

Process-wide state, so a program sets it once (``hierloc serve``, ``replay``, ``evaluate``, the
benchmarks), never a :class:`~hierloc.localizer.Localizer` (several live in one evaluation).
"""

from __future__ import annotations

import cv2
from threadpoolctl import threadpool_limits


def _network_beside(profile) -> bool:
    return bool(profile.localizer.concurrent) and profile.localizer.prior == "retrieval"


def configure_threads(profile, stream: bool = False) -> dict:
    """Apply ``features.threads`` and ``matching.blas_threads`` (0 = auto: one thread each when
    the retrieval network runs beside the local features: one core each on a 2-core robot, measured
    fastest by ``hierloc-bench concurrency``; OpenBLAS's idle workers spin after each product and
    took the next frame's cores otherwise). ``stream``: the process tracks a camera stream
    (:mod:`hierloc.tracking`), where most frames run no network beside the features: OpenCV gets
    ``stream.tracking_threads`` (unless ``features.threads`` says otherwise), once for the process,
    never changed per frame. Returns what was set (0: left as it was)."""
    opencv = int(profile.features.threads)
    if opencv == 0 and stream and int(profile.stream.tracking_threads):
        opencv = int(profile.stream.tracking_threads)
    elif opencv == 0 and _network_beside(profile):
        opencv = 1
    if opencv:
        cv2.setNumThreads(opencv)
    blas = int(profile.matching.blas_threads)
    if blas == 0 and _network_beside(profile):
        blas = 1
    if blas:
        threadpool_limits(blas, user_api="blas")
    return {"opencv": opencv, "blas": blas}
