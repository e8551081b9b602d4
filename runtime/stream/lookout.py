"""Where a tracked frame looks (issue 19, issue 31 item 3): the keyframes covisible with the last
pose's inliers and those nearest to the predicted pose (the tracking prior, no network), and the
background check: the retrieval network run beside the stream on one frame, its verdict (do its
frames share the place of the tracked ones? :func:`shares_place`) and its retrieved frames, taken by a
later frame when ready."""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass

import numpy as np

from ..localize.priors import ThumbnailFirst
from ..log import get_logger
from ..map.schema import THUMBNAIL_ARRAYS
from ..threads import holding_a_core

log = get_logger("tracking")


def covisible_frames(map, point_ids: np.ndarray, num: int) -> np.ndarray:
    """The ``num`` keyframes that observe the most of ``point_ids`` (most first; ties by index)."""
    point_ids = np.asarray(point_ids, dtype=np.int64)
    if num <= 0 or len(point_ids) == 0:
        return np.zeros(0, np.int32)
    indptr = np.asarray(map.arrays["point_obs_indptr"])
    observers = np.asarray(map.arrays["point_obs_keyframe"])
    starts, ends = indptr[point_ids], indptr[point_ids + 1]
    lengths = ends - starts
    # the observations of every point, gathered without a Python loop
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    keyframes = observers[np.arange(int(lengths.sum())) + offsets]
    counts = np.bincount(keyframes, minlength=map.num_keyframes)
    seen = np.flatnonzero(counts)
    order = seen[np.lexsort((seen, -counts[seen]))]
    return order[:num].astype(np.int32)


def shares_place(map, retrieved, tracked, min_shared: float) -> bool:
    """Whether ``retrieved`` keyframes and ``tracked`` ones are one place: a keyframe in both, or a
    retrieved keyframe with at least ``min_shared`` of its points observed by the tracked keyframes
    (the share place recall counts, issue 32). Frames alone are too strict for a weak network: near
    the right place it retrieves the neighbours of the tracked keyframes, not them."""
    retrieved, tracked = np.asarray(retrieved, np.int64), np.asarray(tracked, np.int64)
    if len(retrieved) == 0 or len(tracked) == 0:
        return False
    if np.isin(retrieved, tracked).any():
        return True
    indptr, points = np.asarray(map.keyframe_obs_indptr), np.asarray(map.keyframe_obs_point)
    seen = np.unique(np.concatenate([points[indptr[k] : indptr[k + 1]] for k in tracked]))
    for k in retrieved:
        own = points[indptr[k] : indptr[k + 1]]
        if len(own) and np.isin(own, seen).mean() >= min_shared:
            return True
    return False


#: how a keyframe's viewing direction weighs against its position in :func:`nearest_keyframes`:
#: a radian of optical-axis angle counts as this many metres (a camera turning in place, TUM's
#: rpy, is ranked by direction; one driving along a road, KITTI, by position)
METRES_PER_RADIAN = 1.0


def nearest_keyframes(map, world_from_camera: np.ndarray, num: int, metres_per_radian: float = METRES_PER_RADIAN) -> np.ndarray:
    """The ``num`` keyframes nearest to a pose: camera centre distance plus the optical axes'
    angle (``metres_per_radian``), nearest first."""
    poses = np.asarray(map.keyframe_world_from_camera)
    if len(poses) == 0 or num <= 0:
        return np.zeros(0, np.int32)
    distance = np.linalg.norm(poses[:, :3, 3] - world_from_camera[:3, 3], axis=1)
    angle = np.arccos(np.clip(poses[:, :3, 2] @ world_from_camera[:3, 2], -1.0, 1.0))
    score = distance + metres_per_radian * angle
    count = min(int(num), len(score))
    best = np.argpartition(score, count - 1)[:count]
    return best[np.argsort(score[best], kind="stable")].astype(np.int32)


def tracking_prior_frames(map, point_ids, predicted_world_from_camera, num_covisible: int, num_nearest: int) -> np.ndarray:
    """Prior frames of a tracked frame: the covisible keyframes of the last pose's inliers, then
    the keyframes nearest to the predicted pose that are not among them (int32, best first)."""
    covisible = covisible_frames(map, point_ids, num_covisible)
    if num_nearest <= 0 or predicted_world_from_camera is None:
        return covisible
    nearest = nearest_keyframes(map, predicted_world_from_camera, num_nearest + len(covisible))
    extra = nearest[~np.isin(nearest, covisible)][:num_nearest]
    return np.concatenate([covisible, extra]).astype(np.int32)


def offpath_prior_frames(map, config, check, frame: int, inlier_ids, anchor) -> np.ndarray | None:
    """The prior frames of a relocalization that runs no network (the tracker's, under a budget the
    network does not fit): ``check``'s retrieved frames (a :class:`CheckVerdict` of this stream, or
    None) if it ran within ``stream.background_prior_frames`` frames of ``frame``, then the keyframes
    covisible with ``inlier_ids`` (the last consistent pose's) and those nearest to ``anchor`` (a pose,
    or None), ``stream.background_widen`` times the tracked frames' numbers; with neither, an older
    check's frames. Each once, in the order found (the check's first); None with nothing at all."""
    fresh = check is not None and frame - check.frame <= config.background_prior_frames
    parts = [check.retrieved] if fresh else []
    widen = max(int(config.background_widen), 1)
    if inlier_ids is not None and len(inlier_ids):
        parts.append(covisible_frames(map, inlier_ids, config.covisible_frames * widen))
    if anchor is not None:
        parts.append(nearest_keyframes(map, anchor, (config.covisible_frames + config.nearest_frames) * widen))
    if not parts and check is not None:
        parts = [check.retrieved]  # lost: an older check of this stream is still a place to look
    if not parts:
        return None
    frames = np.concatenate([np.asarray(p, np.int32) for p in parts])
    _, first = np.unique(frames, return_index=True)
    return frames[np.sort(first)]


@dataclass
class CheckVerdict:
    """A background retrieval check, judged: the frame it ran on (the tracker's frame count and
    stream generation), its retrieved frames, whether they share the place of that frame's tracked
    prior frames (:class:`BackgroundCheck`'s ``agrees``), the check's time (ms, off the frame's
    critical path) and what retrieved them: ``network``, or ``first`` (the cheap first pass, which
    agreed, so the network did not run)."""

    frame: int
    generation: int
    retrieved: np.ndarray
    agrees: bool
    check_ms: float
    by: str = "network"


#: the nice value of the background check's thread: the network yields the cores to the frame's own
#: SIFT and matching threads and takes what they leave (tum_rpy, a budget of half the free stream's
#: p50, 120 frames: 5-7 % of frames over at nice 0, 3-6 % at 19, in alternating runs). Not SCHED_IDLE: a
#: frame that must wait for a pending check (the network is the frame's now) would then wait behind a
#: thread that never runs while other processes keep the cores busy; at 19 it still gets its share.
CHECK_NICE = 19


def _lower_priority() -> None:
    """The calling thread's nice value to :data:`CHECK_NICE` (Linux: a thread's own; without
    ``setpriority``, or where refused, the thread keeps its priority)."""
    if not hasattr(os, "setpriority"):
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), CHECK_NICE)
    except OSError as error:  # a sandbox may refuse it: the check still runs, at the frame's priority
        log.debug("background check at normal priority: %s", error)


class BackgroundCheck:
    """The periodic retrieval check of a tracked frame (step 1 (b)) in a worker thread: the network
    runs beside the frame (ONNX Runtime releases the GIL) and its verdict is taken when ready, by a
    later frame, never blocking one. One job at a time, on its own copy of the frame: the prior
    source keeps buffers, so the tracker waits for a pending job before it runs the network itself.
    ``agrees(retrieved, tracked)``: the verdict (the tracker's: :func:`shares_place` on its map; None:
    a tracked frame among the retrieved ones).

    ``first`` (``prior_frames(gray, num)``, no network: ``stream.check_first``'s keyframe thumbnails,
    :class:`hierloc.localize.priors.ThumbnailFirst`) is asked first; where its frames agree with the tracked
    ones that is the verdict, and the network runs only where they do not. A network beside a tracked frame
    holds one of two cores: kitti07's tracked frames right after a check's launch took 7-28 % longer than the
    frame before, the frame budget's misses (docs/DECISIONS.md). ``by_first`` / ``by_network`` count the checks
    each decided (:meth:`counts`)."""

    def __init__(self, source, num: int, agrees=None, first=None):
        self.source = source
        self.num = int(num)
        self.agrees = agrees or (lambda retrieved, tracked: bool(np.isin(retrieved, tracked).any()))
        self.first = first
        self.by_first = 0
        self.by_network = 0
        self._worker = ThreadPoolExecutor(1, "hierloc-check", initializer=_lower_priority)
        self._job: tuple[Future, int, int, np.ndarray] | None = None
        self._gray: np.ndarray | None = None

    @staticmethod
    def first_pass(map, profile):
        """The check's first pass (``stream.check_first``): the map's keyframe thumbnails in their own
        :class:`~hierloc.localize.priors.ThumbnailFirst` (the check's thread keeps its buffers), or None: off,
        or a map without thumbnails (logged; every check runs the network)."""
        if profile.stream.check_first == "none":
            return None
        if not all(map.has(name) for name in THUMBNAIL_ARRAYS):
            log.info("stream.check_first thumbnail not used: the map has no keyframe thumbnails (every check runs the network)")
            return None
        return ThumbnailFirst(map, profile.retrieval)

    def counts(self) -> dict:
        """The checks judged so far, by what decided them (the benchmarks' ``background_checks``)."""
        return {"by_first_pass": self.by_first, "by_network": self.by_network}

    @property
    def pending(self) -> bool:
        return self._job is not None

    def start(self, gray: np.ndarray, frame: int, generation: int, tracked_frames: np.ndarray) -> bool:
        """Start a check of ``gray`` (copied) unless one is pending; whether it started."""
        if self._job is not None:
            return False
        if self._gray is None or self._gray.shape != gray.shape:
            self._gray = np.empty_like(gray)
        np.copyto(self._gray, gray)
        own = self._gray
        tracked = np.asarray(tracked_frames, np.int32).copy()

        def run():
            started = time.perf_counter()
            if self.first is not None:
                frames = np.asarray(self.first.prior_frames(own, self.num), dtype=np.int32).copy()
                if self.agrees(frames, tracked):  # judged here: the network's verdict is not needed
                    return frames, (time.perf_counter() - started) * 1e3, "first"
            with holding_a_core():  # the frames' split kernels keep to their own core meanwhile
                frames = np.asarray(self.source.prior_frames(own, self.num), dtype=np.int32).copy()
                return frames, (time.perf_counter() - started) * 1e3, "network"

        self._job = (self._worker.submit(run), frame, generation, tracked)
        return True

    def take(self, wait: bool = False) -> CheckVerdict | None:
        """The pending check's verdict once it is done (``wait``: block until it is), else None.
        A check that failed (the source raised) is logged and dropped."""
        if self._job is None or not (wait or self._job[0].done()):
            return None
        future, frame, generation, tracked = self._job
        self._job = None
        try:
            retrieved, check_ms, by = future.result()
        except Exception as error:  # a failed check must not stop the stream: the next one runs later
            log.warning("background retrieval check of frame %d failed: %s", frame, error)
            return None
        if by == "first":
            self.by_first += 1
            return CheckVerdict(frame, generation, retrieved, True, check_ms, by)
        self.by_network += 1
        return CheckVerdict(frame, generation, retrieved, bool(self.agrees(retrieved, tracked)), check_ms, by)

    def settle(self) -> None:
        """Block until the pending check (if any) has finished; its verdict stays for :meth:`take`
        (a benchmark running several streams in one process keeps one's network out of another's frame)."""
        if self._job is not None:
            wait([self._job[0]])

    def close(self) -> None:
        self._worker.shutdown(wait=True)
