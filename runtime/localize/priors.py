"""Sources of prior frames: the N map keyframes a query is matched against.

* ``retrieval``: global-descriptor retrieval (:class:`hierloc.localize.retrieval.RetrievalPrior`, the
  paper's pipeline); needs the retrieval model and a map that carries keyframe descriptors.
* ``oracle``: the keyframes nearest to the ground-truth pose, in position and viewing direction
  (the paper's "Perfect" baseline). Needs the ground truth, so it is for evaluation only: the
  caller computes it with :func:`oracle_prior_frames` and passes it to ``localize``.
* ``all``: every keyframe (direct matching against the whole map, clustered into places).

Every source returns int32 keyframe indices, best first.
"""

from __future__ import annotations

import time
import typing
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from ..config import PriorSource
from ..geometry import rank_views_by_pose
from ..map.schema import THUMBNAIL_ARRAYS

PRIOR_SOURCES = typing.get_args(PriorSource)
#: retrieval.cascade: the first passes its share is counted over, and how often a frame tries it while the share
#: is under retrieval.cascade_min_share
CASCADE_WINDOW = 16
CASCADE_PROBE_EVERY = 8


def all_prior_frames(map) -> np.ndarray:
    return np.arange(map.num_keyframes, dtype=np.int32)


def oracle_prior_frames(map, world_from_camera: np.ndarray, num: int, max_angle_deg: float = 60.0) -> np.ndarray:
    """The ``num`` keyframes nearest to a (ground-truth) pose in position and viewing direction.

    Keyframes looking within ``max_angle_deg`` of the query's optical axis are ranked by camera
    centre distance; if fewer than ``num`` qualify, the others follow, ranked by angle. Position
    alone would pick a keyframe facing away; direction alone one across the scene.
    """
    poses = np.asarray(map.keyframe_world_from_camera)
    if len(poses) == 0:
        return np.zeros(0, dtype=np.int32)
    return rank_views_by_pose(poses, np.asarray(world_from_camera, np.float64), max_angle_deg)[: int(num)].astype(np.int32)


class AllSource:
    def __init__(self, map):
        self._frames = all_prior_frames(map)
        self.last_timings = {}

    def prior_frames(self, image_gray: np.ndarray, num: int) -> np.ndarray:
        return self._frames


def make_fusion(map, profile, descriptor_dim: int | None = None, word_index=None):
    """What reorders the network's candidates once the frame's features exist, or None: the
    profile's ``retrieval.fusion`` (:class:`hierloc.localize.votes.VoteFusion`) and ``retrieval.rerank``
    (:class:`hierloc.localize.votes.GeometricRerank`), the rerank after the fusion when both are on; None for
    neither, a prior other than retrieval, or a map without its matching vocabulary (logged), or
    local features of another ``descriptor_dim`` than its vocabulary's (a baseline's FREAK: logged)."""
    config = profile.retrieval
    if (config.fusion == "none" and config.rerank == "none") or profile.localizer.prior != "retrieval" or map.num_keyframes == 0:
        return None
    if descriptor_dim is not None and map.has("match_words") and int(np.asarray(map.match_words).shape[1]) != int(descriptor_dim):
        from ..log import get_logger

        get_logger("priors").info(f"retrieval.fusion / rerank off: {descriptor_dim}-dim local features, the map's vocabulary is of another")
        return None
    from .votes import GeometricRerank, VoteFusion

    steps = []
    try:
        if config.fusion != "none":
            steps.append(VoteFusion(map, config.fusion_weight, config.fusion_candidates, profile.matching.ratio))
        if config.rerank != "none":
            pose = profile.pose
            steps.append(
                GeometricRerank(
                    map,
                    config.rerank,
                    config.rerank_candidates,
                    profile.matching.ratio,
                    config.rerank_iterations,
                    pose.reprojection_error_px,
                    pose.min_inliers,
                    word_index,
                )
            )
    except ValueError as error:
        from ..log import get_logger

        get_logger("priors").warning(f"retrieval.fusion {config.fusion!r} / rerank {config.rerank!r} off: {error}")
        return None
    return steps[0] if len(steps) == 1 else ReorderChain(steps)


def shares_word_index(fusion) -> bool:
    """Whether ``fusion`` (:func:`make_fusion`'s) assigns the frame's words through the place matching's
    vocabulary index (a :class:`hierloc.localize.votes.GeometricRerank` that shares it)."""
    steps = getattr(fusion, "steps", [fusion])
    return any(getattr(step, "word_index", None) is not None for step in steps)


def verified_rerank(fusion) -> dict | None:
    """The last reordering's verified re-rank pose (:class:`hierloc.localize.votes.GeometricRerank`'s
    ``last`` with ``world_from_camera``, ``points_2d``, ``points_3d``, ``point_ids``), or None."""
    for step in getattr(fusion, "steps", [fusion]):
        last = getattr(step, "last", None) or {}
        if last.get("verified") and "point_ids" in last:
            return last
    return None


class ReorderChain:
    """Several reorderings of the candidates in turn (``reorder(network, features, num)``): each
    but the last keeps the most candidates any of them asks for."""

    def __init__(self, steps):
        self.steps = list(steps)
        self.candidates = max(step.candidates for step in self.steps)

    def reorder(self, network, features, num: int):
        for step in self.steps[:-1]:
            network = step.reorder(network, features, max(int(num), self.candidates))
        return self.steps[-1].reorder(network, features, num)


class ThumbnailFirst:
    """``retrieval.cascade: thumbnail``'s first pass: ``prior_frames(gray, num)``, the ``num`` keyframes whose
    32x24 thumbnails (PCA'd on the map, :mod:`hierloc.localize.thumbnail`) are nearest the frame's: no network.
    ``last_timings``: its ``global_search``."""

    def __init__(self, map, config):
        from .retrieval import GlobalIndex, _project_into
        from .thumbnail import thumbnail_descriptor

        self._describe, self._project = thumbnail_descriptor, _project_into
        self.mean = np.ascontiguousarray(map.thumbnail_pca_mean, np.float32)
        self.components = np.ascontiguousarray(map.thumbnail_pca_components, np.float32)
        self.index = GlobalIndex(map.keyframe_thumbnail_pca, config)
        self._projected = np.empty(self.components.shape[1], np.float32)
        self.last_timings: dict[str, float] = {}

    def prior_frames(self, image_gray: np.ndarray, num: int) -> np.ndarray:
        start = time.perf_counter()
        frames = self.index.search(self._project(self._describe(image_gray), self.mean, self.components, self._projected), num)
        self.last_timings = {"global_search": (time.perf_counter() - start) * 1e3}
        return frames


def make_first_pass(map, profile, source, fusion, governed: bool) -> ThumbnailFirst | None:
    """The profile's ``retrieval.cascade`` first pass, or None: off, or it cannot stand in for the network here
    (logged once): the prior is not the network's (a baseline's or a caller's source), no re-rank pose to verify
    (``retrieval.rerank: pose`` and ``localizer.rerank_pose_min_inliers`` > 0), a governor (its cost model plans the
    network on every relocalization), or a map without keyframe thumbnails."""
    # the network's source runs alone when the first pass does not stand (RetrievalPrior.alone)
    if profile.retrieval.cascade == "none" or not callable(getattr(source, "alone", None)) or map.num_keyframes == 0:
        return None
    steps = getattr(fusion, "steps", [fusion])
    why = ""
    if not any(getattr(step, "mode", None) == "pose" for step in steps) or profile.localizer.rerank_pose_min_inliers <= 0:
        why = "it needs the re-rank's pose (retrieval.rerank: pose, localizer.rerank_pose_min_inliers > 0)"
    elif governed:
        why = "the governor plans the network on every relocalization"
    elif not all(map.has(name) for name in THUMBNAIL_ARRAYS):
        why = "the map has no keyframe thumbnails (hierloc map refit-retrieval --images adds them)"
    if why:
        from ..log import get_logger

        get_logger("priors").info(f"retrieval.cascade {profile.retrieval.cascade} not used: {why}")
        return None
    source.alone()  # the network's session for the frames the first pass does not stand for: now, not on a frame
    return ThumbnailFirst(map, profile.retrieval)


def make_prior_source(name: str, map, profile):
    """The prior source named in the profile (``oracle`` has none: the caller passes frames)."""
    if name == "all":
        return AllSource(map)
    if name == "retrieval":
        from .retrieval import RetrievalPrior

        return RetrievalPrior(map, profile)  # ValueError/OSError: no model, no keyframe descriptors
    if name == "oracle":
        return None
    raise ValueError(f"unknown prior source {name!r}; use one of {PRIOR_SOURCES}")


class PriorStage:
    """The prior frames of each frame, from ``source`` (``prior_frames(gray, num)``, optionally
    ``last_timings``): in a worker thread beside the local features when ``concurrent`` (ONNX
    Runtime and OpenCV release the GIL), else after them.

    With the knobs' ``prior_overlap`` (a stream), frame k takes frame k-1's prior frames and its
    own network job runs beside all of frame k, serving frame k+1; the first such frame runs its
    own job beside its features and keeps the result for the next one.
    ``start(gray, num, overlap, given)`` returns a job whose ``wait(profiler)`` gives the int32
    prior frames and adds the network's timings to the profiler."""

    def __init__(
        self,
        source,
        concurrent: bool,
        select=None,
        fusion=None,
        first=None,
        first_bar: int = 0,
        first_min_share: float = 0.0,
        prior_bar=None,
    ):
        """``select``: asks the source for ``select.num_candidates(N)`` frames and keeps
        ``select.select_prior(candidates, N)`` (:class:`hierloc.localize.clustering.GrownClusterer`'s diverse
        prior frames); None: the source's N. ``fusion`` (:func:`make_fusion`: the profile's
        ``retrieval.fusion: votes`` and/or ``retrieval.rerank``): the source's ``fusion.candidates``
        best reordered with the frame's own features once they exist (``wait(profiler, features)``;
        its time counted in the frame's ``global_search``), then selected; None: the source's
        ranking alone. ``first`` (:func:`make_first_pass`, with the fusion's re-rank pose): its candidates are
        re-ranked first, and the network runs only when that verifies no pose of ``first_bar`` inliers
        (:class:`_CascadeJob`), while the first pass stood on at least ``first_min_share`` of the last
        :data:`CASCADE_WINDOW` frames it ran on (:meth:`_first_pass_pays`). ``prior_bar`` (at most ``first_bar``;
        None: ``first_bar``): the verified inliers at which the first pass's candidates stand for the network's as
        the prior frames, its pose passed on only at ``first_bar``."""
        self.source = source
        self.select = select
        self.fusion = fusion
        self.first = first if fusion is not None and source is not None else None
        # the fusion's pose re-rank, which judges the first pass on the network's frames (_judge_first_pass)
        self._pose_rerank = next((step for step in getattr(fusion, "steps", [fusion]) if getattr(step, "mode", None) == "pose"), None)
        self.first_bar = int(first_bar)
        self.prior_bar = self.first_bar if prior_bar is None else min(int(prior_bar), self.first_bar)
        self.first_min_share = float(first_min_share)
        self._first_stood: deque[bool] = deque(maxlen=CASCADE_WINDOW)  # the last first passes: did each stand
        self._since_probe = 0
        self._worker = ThreadPoolExecutor(1, "hierloc-prior") if concurrent else None
        self._overlap_job: Future | None = None  # the network job of the previous frame
        self._overlap_gray = None  # its own copy of the frame: the caller may reuse its buffer

    def _count(self, num: int) -> int:
        count = num if self.select is None else self.select.num_candidates(num)
        return max(count, self.fusion.candidates) if self.fusion is not None else count

    def _prior(self, gray: np.ndarray, num: int) -> np.ndarray:
        """The source's candidates (all of them with fusion: :meth:`_finish` selects)."""
        if self.source is None:
            raise ValueError(
                "the oracle prior needs the ground truth: compute it with "
                "hierloc.localize.priors.oracle_prior_frames(map, world_from_camera, N) and pass prior_frames"
            )
        candidates = self.source.prior_frames(gray, self._count(num))
        if self.fusion is not None or self.select is None:
            return candidates
        return self.select.select_prior(candidates, num)

    def _finish(self, num: int):
        """What the job's candidates become once the frame's features exist: fused and selected."""
        if self.fusion is None:
            return None

        def selected(candidates):
            candidates = np.asarray(candidates, dtype=np.int32)
            # [:num] after selecting too: the paper's clusterer keeps every candidate it is given
            return candidates[:num] if self.select is None else self.select.select_prior(candidates, num)[:num]

        def finish(candidates, features, timings):
            finish.unreranked = None
            if features is not None and len(features):
                start = time.perf_counter()
                count = num if self.select is None else self.select.num_candidates(num)
                candidates = self.fusion.reorder(candidates, features, count)
                timings["global_search"] = timings.get("global_search", 0.0) + (time.perf_counter() - start) * 1e3
                finish.verified = verified_rerank(self.fusion)  # this frame's, read in its own thread
                given = (finish.verified or {}).get("given")
                if given is not None:  # the prior frames had the re-rank's pose not reordered them (rerank_fallback)
                    finish.unreranked = selected(given)
            return selected(candidates)

        return finish

    def _timings(self) -> dict:
        return dict(getattr(self.source, "last_timings", None) or {})

    def start(self, gray: np.ndarray, num: int, overlap: bool = False, given=None) -> _PriorJob:
        if given is not None:
            return _PriorJob(lambda: (given, {}))
        if self.first is None or overlap:
            return self._network_job(gray, num, overlap)
        if self._first_pass_pays():
            return _CascadeJob(self, gray, num)
        job = self._network_job(gray, num, overlap)
        job.judge = lambda verified, features, timings: self._judge_first_pass(gray, num, verified, features, timings)
        return job

    def _judge_first_pass(self, gray: np.ndarray, num: int, verified, features, timings: dict) -> None:
        """On a frame the network ran for beside its features (the first pass under its share), whether the
        first pass would have stood, counted with the frames that tried it: the network's verified pose's inliers
        among the points the thumbnail's candidates observe (:meth:`~hierloc.localize.votes.GeometricRerank.inliers_among`),
        at least ``prior_bar``. Without it the share learnt only from one frame in :data:`CASCADE_PROBE_EVERY`, and
        after a stretch the first pass failed on it took 48 frames or more to try it again (tum_rpy_split: 57
        of 119 frames without the network where 76 would have stood; DECISIONS.md). Nothing is counted where the
        network's re-rank verified no pose."""
        rerank = self._pose_rerank
        if verified is None or rerank is None or features is None or len(features) == 0:
            return
        start = time.perf_counter()
        top = self.first.prior_frames(gray, self._count(num))[: rerank.candidates]
        self._first_stood.append(rerank.inliers_among(top, verified, features.camera) >= self.prior_bar)
        timings["global_search"] = timings.get("global_search", 0.0) + (time.perf_counter() - start) * 1e3

    def _network_job(self, gray: np.ndarray, num: int, overlap: bool) -> _PriorJob:
        """The network's job: beside the features on the worker (or here without one), or the overlap's."""
        if self._worker is None or self.source is None:
            return _PriorJob(lambda: (self._prior(gray, num), self._timings()), self._finish(num))
        if overlap and self._overlap_job is not None:
            previous, self._overlap_job = self._overlap_job, None

            def overlapped():
                prior, timings = previous.result()
                self._overlap_job = self._submit_copy(gray, num)
                # the network ran beside the previous frame: only its global search is this frame's
                return prior, {"global_search": timings.get("global_search", 0.0)}

            return _PriorJob(overlapped, self._finish(num))
        if self._overlap_job is not None:  # stale (the knobs changed), and it reads our buffer
            self._overlap_job.result()
            self._overlap_job = None
        pending = self._worker.submit(self._prior, gray, num)

        def beside():
            prior = pending.result()
            if overlap:  # the first overlapped frame: served to the next as if its job ran beside this one
                self._overlap_job = Future()
                self._overlap_job.set_result((np.asarray(prior, dtype=np.int32).copy(), {}))
            return prior, self._timings()

        return _PriorJob(beside, self._finish(num))

    def drop_first(self) -> None:
        """No first pass from now on (a stream's relocalizations: ``stream.cascade: false``), and the network's
        session made for it given back (:meth:`RetrievalPrior.release_alone`; never run in a stream: a tum_rpy stream's
        RSS after 40 frames 437 -> 421 MB, 2026-12-25)."""
        self.first = None
        release = getattr(self.source, "release_alone", None)
        if callable(release):
            release()

    def _first_pass_pays(self) -> bool:
        """Whether this frame tries the first pass: it stood on ``first_min_share`` of the last frames that tried
        it (or fewer have), else once every :data:`CASCADE_PROBE_EVERY` frames (the scene may have changed).
        A frame it does not stand for pays the network after its features instead of beside them: ~10 % more
        (tum_rpy_split, 16 % standing: per frame p50 1.88x -> 2.06x a plain SIFT; DECISIONS.md)."""
        stood = self._first_stood
        if len(stood) < stood.maxlen or sum(stood) >= self.first_min_share * len(stood):
            return True
        self._since_probe += 1
        if self._since_probe < CASCADE_PROBE_EVERY:
            return False
        self._since_probe = 0
        return True

    def _submit_copy(self, gray: np.ndarray, num: int) -> Future:
        # One buffer is enough: the previous job's result is always taken before the next is submitted.
        if self._overlap_gray is None or self._overlap_gray.shape != gray.shape:
            self._overlap_gray = np.empty_like(gray)
        own = self._overlap_gray
        np.copyto(own, gray)
        return self._worker.submit(lambda: (self._prior(own, num), self._timings()))

    def close(self) -> None:
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None


class _PriorJob:
    def __init__(self, result, finish=None):
        self._result = result
        self._finish = finish  # fusion with the frame's features, then selection (PriorStage._finish)
        self.verified: dict | None = None  # the frame's verified re-rank pose and its matches (after wait)
        self.unreranked: np.ndarray | None = None  # the prior frames before that pose reordered them (after wait)
        self.judge = None  # judge(verified, features, timings): would the cascade's first pass have stood (PriorStage)

    def wait(self, profiler=None, features=None) -> np.ndarray:
        """The prior frames; ``features``: the frame's local features, which the fusion (if any) needs."""
        prior, timings = self._result()
        if self._finish is not None:
            timings = dict(timings)
            prior = self._finish(prior, features, timings)
            self.verified = getattr(self._finish, "verified", None)
            self.unreranked = getattr(self._finish, "unreranked", None)
            if self.judge is not None:
                self.judge(self.verified, features, timings)
        return _counted(prior, timings, profiler)


def _counted(prior, timings: dict, profiler) -> np.ndarray:
    """A job's prior frames (int32), its network and global search times added to the frame's ``profiler``."""
    if profiler is not None:
        for stage in ("network", "global_search"):
            if timings.get(stage) is not None:
                profiler.add_ms(stage, float(timings[stage]))
    return np.asarray(prior, dtype=np.int32).reshape(-1)


class _CascadeJob:
    """``retrieval.cascade``: once the frame's features exist, the first pass's candidates (the thumbnail's, no
    network) re-ranked with them; when that verifies a pose with the stage's ``prior_bar`` RANSAC inliers, those
    are the prior frames, with the pose too at ``first_bar`` (the localizer refines and judges it, ``_rerank_pose``;
    under it the place search runs on them), and the network does not run. Otherwise the network runs now, alone
    on the cores (``alone=True``: its own session with every core), and its candidates are re-ranked as without
    the cascade. ``first_pass``: whether the first pass stood."""

    def __init__(self, stage: PriorStage, gray: np.ndarray, num: int):
        self.stage, self.gray, self.num = stage, gray, int(num)
        self.verified: dict | None = None
        self.unreranked: np.ndarray | None = None
        self.first_pass = False

    def wait(self, profiler=None, features=None) -> np.ndarray:
        stage, timings = self.stage, {}
        if features is not None and len(features):
            finish = stage._finish(self.num)
            candidates = stage.first.prior_frames(self.gray, stage._count(self.num))
            timings = dict(getattr(stage.first, "last_timings", None) or {})
            prior = finish(candidates, features, timings)
            verified = getattr(finish, "verified", None)
            inliers = int(verified.get("inliers", 0)) if verified is not None else 0
            self.first_pass = verified is not None and inliers >= stage.prior_bar
            stage._first_stood.append(self.first_pass)
            if self.first_pass:
                # its prior frames stand for the network's; its pose only at the pose bar (else the place search)
                self.verified = verified if inliers >= stage.first_bar else None
                self.unreranked = getattr(finish, "unreranked", None)
                return _counted(prior, timings, profiler)
        finish = stage._finish(self.num)
        candidates = stage.source.prior_frames(self.gray, stage._count(self.num), alone=True)
        network = dict(stage.source.last_timings)
        network["global_search"] = network.get("global_search", 0.0) + timings.get("global_search", 0.0)
        prior = finish(candidates, features, network)
        self.verified = getattr(finish, "verified", None)
        self.unreranked = getattr(finish, "unreranked", None)
        return _counted(prior, network, profiler)
