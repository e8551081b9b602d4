"""A camera stream (issue 19): track while it is safe, relocalize with the hierarchy when it is
not, and say which.

:class:`Tracker` wraps a :class:`~hierloc.localize.localizer.Localizer` and keeps the stream's state
between frames. Per frame:

1. **Prior.** With a confirmed pose to track from, the prior frames are the keyframes that
   observe the most of the last pose's inlier points (the map's covisibility,
   ``stream.covisible_frames``) plus the keyframes nearest to the predicted pose in position and
   viewing direction (``stream.nearest_frames``); the network does not run (``prior_used:
   tracking``). The profile's prior (retrieval: the paper's hierarchy) runs instead (a) when there
   is no confirmed pose, after a failure or a frame with fewer than ``stream.min_inliers``
   inliers, (b) every ``stream.retrieval_every`` frames (or ``retrieval_every_s`` seconds) as a
   background check, and (c) on the frame after a check whose prior frames share no place with the
   tracked ones (:func:`~hierloc.stream.lookout.shares_place`, ``stream.check_min_shared``), or after
   a relocalization that found neither the tracked frames nor a pose on the motion model.
2. **Motion model and guided matching.** A constant-velocity prediction from the last two
   consistent poses (:class:`MotionModel`) gives the frame's pose; the tracked places' points are
   projected with it and each keypoint is matched only within ``stream.search_radius_px``
   (:mod:`hierloc.stream.guided`), and once more with the pose found when that had fewer than
   ``stream.refine_below_inliers`` inliers (cheaply: :func:`~hierloc.stream.guided.second_pass_due`,
   :class:`~hierloc.stream.guided.SeededPose`). Fewer than ``stream.min_inliers`` inliers: the full place search on
   the same places; no pose at all, or one off the motion model: the hierarchy on the same frame
   (its time is the frame's). A flow rung (``stream.tracking: flow`` or the governor's, :mod:`hierloc.stream.flow`)
   first follows the last consistent pose's inliers into the frame by optical flow, PnP on them; the
   guided pass above only when that fails or after ``stream.flow_max_frames`` flow frames in a row.
3. **Consistency.** A pose is ``consistent`` when it agrees with the motion model
   (:func:`agrees`): reached from the last consistent pose at no more than ``stream.max_speed``,
   within ``max_deviation_m + max_acceleration * dt^2 / 2`` of the constant-velocity prediction
   once a velocity is known, and within ``max_angular_speed * dt`` of the predicted rotation. A
   pose that does not starts (or extends) a chain of relocalized poses; ``stream.confirm``
   successive poses of a chain that agree with each other confirm it (the chain becomes the
   motion model). Unconfirmed poses are published with ``consistent: false`` and nothing is
   tracked from them. ``stream.max_inconsistent`` frames in a row without a consistent pose drop
   the motion model (a kidnapped camera): only a confirmed chain starts tracking again.

Every result carries ``prior_used`` (``tracking``, or the profile's prior), ``tracking_state``
(after the frame: ``tracking`` with a consistent pose, ``relocalizing`` while a motion model or a
chain is held, ``lost`` with neither), ``consistent`` and ``predicted_from`` (``odometry`` where
an odometry input (:mod:`hierloc.serve.odometry`) covers the frame's stamp: the last consistent pose
moved by the measured motion, held to the same tolerances; else ``motion``; ``none`` without a
motion model). Stamps are capture times in seconds (:func:`stream_stamp` for recordings).
"""

from __future__ import annotations

import re
from functools import partial

import numpy as np

from ..features.base import Features
from ..localize.clustering import Place
from ..localize.localizer import Front
from ..localize.places import PlaceSearch
from ..log import get_logger
from .flow import FlowTracker, flow_frame
from .guided import GuidedMatcher, SeededPose, second_pass_due
from .lookout import BackgroundCheck, CheckVerdict, nearest_keyframes, offpath_prior_frames, shares_place, tracking_prior_frames
from .motion import ChainEvidence, MotionModel, StampedPose, agrees, chain_confirms, predict  # noqa: F401 (re-exported: the motion model)

log = get_logger("tracking")
_STAMP = re.compile(r"^\d+\.\d+$")


def stream_stamp(name: str, index: int, interval_s: float) -> float:
    """A recorded frame's capture time: its name's stem when that is a decimal number of seconds
    (TUM's ``1305031229.564425.jpg``), else ``index * interval_s`` (KITTI's ``000001.png`` is a
    frame number, not a time)."""
    stem = str(name).rsplit("/", 1)[-1]
    stem = stem.rsplit(".", 1)[0] if "." in stem else stem
    if _STAMP.match(stem):
        return float(stem)
    return float(index) * float(interval_s)


class Tracker:
    """``Tracker(localizer).localize(image, camera, stamp=...)``: one camera's frames in order.

    ``profile``, ``map``, ``profiler``, ``governor``, ``prior_source``, ``extractor`` and ``search``
    are the localizer's, read through. ``reset()`` forgets the stream (a new sequence, a reloaded map)."""

    tracks = True

    def __init__(self, localizer, config=None, odometry=None):
        """``odometry``: an :class:`~hierloc.serve.odometry.OdometryTrack` (``relative(t0, t1)``), the
        prediction where it covers the frame's stamp."""
        self.localizer = localizer
        localizer.frames_on_their_own = False  # features.rich_*: its frames follow stream.rich_* instead
        self.config = config or localizer.profile.stream
        self.odometry = odometry
        profile = localizer.profile
        max_points = max(int(localizer.map.num_points), 1)
        self.guided = GuidedMatcher(
            localizer.map,
            profile.matching,
            self.config.search_radius_px,
            profile.features.max_keypoints,
            max_points,
            self.config.ratio_neighbourhood,
        )
        search = localizer.search
        self.guided_search = PlaceSearch(self.guided, search.pose, search.correspondences, "pooled", localizer.profiler)
        self.refine_pose = SeededPose(search.pose)  # the second pass's PnP (stream.refine_seeded)
        self.second_passes_skipped = 0  # frames whose second guided pass did not fit the budget
        self.refine_search = PlaceSearch(self.guided, self.refine_pose, search.correspondences, "pooled", localizer.profiler)
        self.guided.warm_up()
        self.frames = 0
        self.tracked_frames = 0  # frames whose prior was the tracking prior (the network skipped)
        self.offpath_frames = 0  # relocalizations from a prior that needed no network on the frame (prior_used background)
        self.weak_guided_kept = 0  # guided poses under stream.min_inliers kept because the budget had no place search left
        self._offpath_job = None  # (gray, frame, prior frames, stamp) of this frame's background relocalization
        self.generation = 0  # counts resets: a check started before one judges nothing after it
        self.last_check: CheckVerdict | None = None
        source = getattr(localizer, "prior_source", None)
        background = self.config.background_check and profile.localizer.prior == "retrieval" and source is not None
        place = partial(shares_place, localizer.map, min_shared=self.config.check_min_shared)  # (retrieved, tracked)
        first = BackgroundCheck.first_pass(localizer.map, profile) if background else None  # stream.check_first
        self.check = BackgroundCheck(source, profile.retrieval.num_prior_frames, place, first) if background else None
        governor = getattr(localizer, "governor", None)
        if governor is not None:  # the prior overlap would hand a relocalization a stale prior
            governor.allow_overlap = False
        if hasattr(localizer, "frame_contrast"):  # a stream's frames, tracked and relocalized: stream.contrast_threshold
            localizer.frame_contrast = float(self.config.contrast_threshold) or None
        if not self.config.cascade and hasattr(localizer, "prior"):  # stream.cascade: relocalizations run the network beside
            localizer.prior.drop_first()  # the features (retrieval.cascade's first pass seldom stands after a weak tracked frame)
        elif self.config.cascade_prior_min_inliers and getattr(getattr(localizer, "prior", None), "first", None) is not None:
            localizer.prior.prior_bar = min(int(self.config.cascade_prior_min_inliers), localizer.prior.first_bar)
        self.flow = FlowTracker(self.config)
        rungs = getattr(getattr(governor, "ladder", None), "rungs", [])  # a stand-in governor may have none
        #: whether a tracked frame may run the flow rung (the profile's, or a calibrated one): only
        #: then does a frame keep its image and inliers for the next
        self.flow_possible = self.config.tracking == "flow" or any(r.kind == "flow" for r in rungs)
        self.flow_frames = 0  # frames whose pose came from the optical flow (path flow)
        self.reset()

    # What callers read of a localizer, read through (no __getattr__: a misspelt name fails here).
    profile = property(lambda self: self.localizer.profile)
    map = property(lambda self: self.localizer.map)
    profiler = property(lambda self: self.localizer.profiler)
    governor = property(lambda self: getattr(self.localizer, "governor", None))
    prior_source = property(lambda self: getattr(self.localizer, "prior_source", None))
    extractor = property(lambda self: self.localizer.extractor)
    search = property(lambda self: self.localizer.search)

    def close(self) -> None:
        """Stop the background check's worker and the localizer's."""
        if self.check is not None:
            self.check.close()
        self.localizer.close()

    def reset(self) -> None:
        self.generation = getattr(self, "generation", 0) + 1
        self.motion = MotionModel()
        self.chain: list[StampedPose] = []  # relocalized poses not confirmed yet, oldest first
        self.chain_evidence: list[ChainEvidence] = []  # per chain pose: what confirms it (chain_confirms)
        self.inlier_ids: np.ndarray | None = None  # of the last consistent pose
        self.last_inliers = 0  # its inliers (a pose hint's keyframe points are none)
        self.without_consistent = 0  # frames since the last consistent pose
        self.since_retrieval = 0  # frames since the network last ran
        self.retrieval_stamp: float | None = None
        self.retrieval_next = True  # (a) and (c): the next frame runs the hierarchy
        self.last_stamp: float | None = None
        self.pose_hint: tuple[np.ndarray, float | None] | None = None
        self.flow_tracks = None  # hierloc.stream.flow.FlowTracks of the last consistent pose (None: none to follow)
        self._frame_gray = self._frame_camera = self._due_check = None  # the tracks it leaves; (gray, frame, stamp, tracked): the check due

    def set_initial_pose(self, world_from_camera, stamp: float | None = None) -> None:
        """A pose hint (issue 29: a robot's initial pose, as navigation stacks set one): the stream
        starts over and its next frame is tracked from this pose, without retrieval (the keyframes
        nearest to it are its prior, their points its guided window). ``stamp``: when the camera was
        there (None: one ``stream.frame_interval_s`` before the next frame). The hint is a motion
        model of one pose, not a published pose: a frame off it by more than the stream's speed
        limits relocalizes as after any failure."""
        T = np.asarray(world_from_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError("an initial pose is a finite 4x4 world_from_camera")
        self.reset()
        self.pose_hint = (T, None if stamp is None else float(stamp))

    def _apply_pose_hint(self, stamp: float) -> None:
        taken = getattr(self.odometry, "take_pose_hint", None)  # a hint on the odometry input
        hint = taken() if taken is not None else None
        if hint is not None:
            self.reset()
            self.pose_hint = hint
        if self.pose_hint is None:
            return
        T, hint_stamp = self.pose_hint
        self.pose_hint = None
        if hint_stamp is None or hint_stamp >= stamp:
            hint_stamp = stamp - float(self.config.frame_interval_s)
        self.motion.clear()
        self.motion.add(StampedPose(hint_stamp, T))
        near = nearest_keyframes(self.localizer.map, T, max(int(self.config.covisible_frames), 1))
        self.inlier_ids = np.unique(np.concatenate([self.localizer.map.keyframe_points(int(k)) for k in near])) if len(near) else None
        self.retrieval_next = False
        self.since_retrieval = 0
        self.retrieval_stamp = stamp
        log.info("tracking from an initial pose (%d keyframes near it)", len(near))

    @property
    def tracking_share(self) -> float:
        return self.tracked_frames / self.frames if self.frames else 0.0

    # --- one frame ------------------------------------------------------------------------------
    def localize(self, image, camera, prior_frames=None, deadline=None, setting=None, stamp: float | None = None):
        """The frame's :class:`~hierloc.localize.localizer.Result` with the stream's fields set.
        ``stamp``: capture time (s); None: the last one + ``stream.frame_interval_s``.
        ``prior_frames``: for a relocalization with a caller's prior (the oracle)."""
        config = self.config
        self.localizer.enter_frame()  # the frame's total and budget count this tracker's own work too
        if stamp is None:
            stamp = 0.0 if self.last_stamp is None else self.last_stamp + config.frame_interval_s
        stamp = float(stamp)
        if self.last_stamp is not None and stamp < self.last_stamp:
            log.info("stamps went back (%.3f -> %.3f s): a new stream", self.last_stamp, stamp)
            self.reset()
        self._apply_pose_hint(stamp)
        self.last_stamp = stamp
        self._frame_gray = self._due_check = None  # (a frame that raised leaves no check behind)
        predicted, predicted_from = self._predict(stamp)
        measured = predicted if predicted_from == "odometry" else None
        check_due = self._check_due(stamp)
        trackable = predicted is not None and self.inlier_ids is not None and len(self.inlier_ids) > 0
        rich = config.rich_inliers and trackable and self.last_inliers >= config.rich_inliers  # the last pose had plenty
        self.localizer.tracking_keypoints = int(config.rich_max_keypoints) if rich else None  # (stream.rich_inliers)
        near = (config.covisible_frames, config.nearest_frames)
        tracked_frames = tracking_prior_frames(self.localizer.map, self.inlier_ids, predicted, *near) if trackable else None
        self._take_check(wait=False)  # a check that finished since the last frame
        background = check_due and self.check is not None and prior_frames is None
        offpath = None
        if not (trackable and not self.retrieval_next and (background or not check_due)) and prior_frames is None:
            offpath = self._offpath_prior(predicted, setting)  # None: the network now (it fits, or nothing else)
        if trackable and not self.retrieval_next and (background or not check_due):
            result = self._track(
                image, camera, prior_frames, deadline, setting, stamp, predicted, predicted_from, tracked_frames, background
            )
        elif offpath is not None:
            result = self._relocalize_offpath(self.localizer.front(image, camera, offpath, deadline, setting), stamp)
        else:
            self._take_check(wait=prior_frames is None)  # the network is the frame's now: one job at a time
            # stream.relocalize_at_rung: near a pose (after a consistent weak frame, or a chain's next), the rung's features
            close_by = (trackable and not self.without_consistent) or bool(self.chain)
            reduced = bool(config.relocalize_at_rung and close_by and self.governor is None)
            result = self._relocalize(self.localizer.front(image, camera, prior_frames, deadline, setting, reduced=reduced), stamp)
            elsewhere = tracked_frames is not None and len(tracked_frames) and not np.isin(result.prior_frames, tracked_frames).any()
            if elsewhere and not self._on_motion(result, stamp, measured):  # (c) the places are not the tracked place's,
                self.retrieval_next = True  # nor the pose where tracking was: look again
        self.frames += 1
        result.predicted_from = predicted_from
        self._judge(result, stamp, measured)
        self._after_offpath(result)
        self._launch_check()
        return self.localizer.close_frame(result)

    def _odometry_prediction(self, last: StampedPose, stamp: float):
        if self.odometry is None:
            return None
        motion = self.odometry.relative(last.stamp, stamp)
        return None if motion is None else last.world_from_camera @ motion

    def _predict(self, stamp: float):
        """(predicted world_from_camera or None, what predicted it)."""
        if not self.motion:
            return None, "none"
        measured = self._odometry_prediction(self.motion.history[-1], stamp)
        if measured is not None:
            return measured, "odometry"
        return self.motion.predict(stamp), "motion"

    def _check_due(self, stamp: float) -> bool:
        config = self.config
        if config.retrieval_every and self.since_retrieval + 1 >= config.retrieval_every:
            return True
        return bool(
            config.retrieval_every_s and self.retrieval_stamp is not None and stamp - self.retrieval_stamp >= config.retrieval_every_s
        )

    def _track(self, image, camera, prior_frames, deadline, setting, stamp, predicted, predicted_from, tracked_frames, check=False):
        """A tracked frame: guided matching in the tracked places; with no pose, or one off the motion
        model (a jump?), the hierarchy on this very frame, with the features already extracted (its
        time is the frame's: one profiler frame from the features to the pose). ``check``: the
        periodic retrieval check starts in the background on this frame."""
        localizer, config = self.localizer, self.config
        measured = predicted if predicted_from == "odometry" else None
        opened = None  # (gray, budget) where a flow rung may run: the budget says first whether this frame does
        if self.flow_possible:
            opened = localizer.open_frame(image, camera, tracked_frames, deadline, setting, tracking=True)
            rung = opened[1].rung
            if (rung.kind if rung is not None else config.tracking) == "flow":
                self._start_check(check, opened[0], stamp, tracked_frames)
                result = self._track_flow(opened, camera, predicted, stamp, measured)
                if result is not None:
                    return result  # else the SIFT pass: the flow rung's cost too (calibrated so, taught so)
                check = False  # started
        if opened is None:
            front = localizer.front(image, camera, tracked_frames, deadline, setting, tracking=True)
        else:
            front = localizer.front(image, camera, tracked_frames, deadline, setting, tracking=True, opened=opened)
        self._start_check(check, front.gray, stamp, tracked_frames)
        tracked = localizer.search_places(front, guide=self._guide(predicted, tracked_frames))
        if tracked.estimate is not None and self.motion.agrees(tracked.estimate.world_from_camera, stamp, config, measured)[0]:
            return self._finish_tracked(front, tracked)
        # The worst frame, bounded: guided passes and one full search of the tracked places have run;
        # the hierarchy (the network and another place search) only when the budget predicts it fits.
        points = max((p.num_points for p in front.places), default=0)
        reextract = getattr(front, "reduced", False)
        network_fits = front.budget.relocalization_fits(points, len(front.features), reextract=reextract)
        offpath = None if network_fits or prior_frames is not None else self._offpath_prior(predicted, setting, network_fits=False)
        if offpath is not None and front.budget.relocalization_fits(points, len(front.features), reextract=reextract, network=False):
            # the network does not fit but a prior that needs none does: relocalize now, the network in the background
            again = localizer.reprior(front, offpath)
            result = self._relocalize_offpath(again, stamp)
            result.reason = result.reason and f"{result.reason} (tracking: {tracked.reason or 'no valid pose'})"
            return result
        if not network_fits:
            self.retrieval_next = True  # the next frame relocalizes
            result = self._finish_tracked(front, tracked, counted=tracked.estimate is not None)
            result.reason = result.reason and f"{result.reason} (no relocalization: it cannot fit in the budget)"
            return result
        self._take_check(wait=prior_frames is None)  # the network is the frame's now: one job at a time
        again = localizer.reprior(front, prior_frames)
        outcome = localizer.search_places(again)
        if outcome.estimate is None and tracked.estimate is not None:  # the tracked pose, judged (inconsistent) below
            result = self._finish_tracked(front, tracked)
            self._retrieved(stamp)  # the network ran on this frame
        else:
            result = self._relocalize(again, stamp, outcome)
        result.reason = result.reason and f"{result.reason} (tracking: {tracked.reason or 'no valid pose'})"
        return result

    def _start_check(self, check: bool, gray, stamp: float, tracked_frames) -> None:
        """The periodic check of this tracked frame (when ``check``), started once its pose is out
        (:meth:`_launch_check`): its matching and PnP do not share the cores with the network, and a
        check frame that relocalizes runs the network once (not its check's, then its own)."""
        if check:
            self._due_check = (gray, self.frames, stamp, tracked_frames)

    def _launch_check(self) -> None:
        due, self._due_check = self._due_check, None
        gray, frame, stamp, tracked_frames = due or (None,) * 4
        if due is not None and self.check.start(gray, frame, self.generation, tracked_frames):
            self.since_retrieval, self.retrieval_stamp = 0, stamp

    def _track_flow(self, opened, camera, predicted, stamp, measured):
        """A flow frame (:mod:`hierloc.stream.flow`): the last consistent pose's tracks into this
        image, PnP; its result when that pose has ``stream.min_inliers`` inliers and agrees with the
        motion model, else None (the SIFT pass next, on the same frame). None without tracks to follow
        or after ``stream.flow_max_frames`` flow frames in a row (a SIFT pass refreshes them)."""
        tracks, config = self.flow_tracks, self.config
        if tracks is None or len(tracks) < config.min_inliers or tracks.flow_frames >= config.flow_max_frames:
            return None
        gray, budget = opened
        pose = self.localizer.search.pose
        camera_from_world = np.linalg.inv(predicted)
        outcome, flowed = flow_frame(self.flow, tracks, gray, camera, camera_from_world, pose, budget, self.profiler, config.min_inliers)
        estimate = outcome.estimate
        if estimate is None or estimate.num_inliers < config.min_inliers:
            log.debug("flow frame: %s", outcome.reason or f"{estimate.num_inliers} inliers (< {config.min_inliers})")
            return None
        if not self.motion.agrees(estimate.world_from_camera, stamp, config, measured)[0]:
            return None
        count = len(flowed.point_ids)
        features = Features(flowed.points_2d, np.zeros((count, 0), np.uint8), np.ones(count, np.float32), camera, 1.0)
        self.flow_frames += 1
        return self._finish_tracked(Front(gray, features, budget, camera=camera), outcome)

    def _note_frame(self, front) -> None:
        """The frame's image and camera, for the tracks its pose may leave (only where flow may run)."""
        if self.flow_possible:
            self._frame_gray, self._frame_camera = front.gray, front.camera

    def _keep_tracks(self, result) -> None:
        """The tracks a consistent pose leaves for the next frame's flow (its inliers, its image)."""
        if not self.flow_possible or self._frame_gray is None or not result.success:
            self.flow_tracks = None
            return
        after = self.flow_tracks.flow_frames + 1 if result.path == "flow" and self.flow_tracks is not None else 0
        self.flow_tracks = self.flow.keep(
            self._frame_gray,
            self._frame_camera,
            result.working_camera,
            result.inlier_points_2d,
            result.inlier_point_ids,
            result.inlier_points_3d,
            flow_frames=after,
        )

    def _finish_tracked(self, front, tracked, counted: bool = True):
        """The tracked places' outcome as the frame's result (``prior_used: tracking``); ``counted``:
        the frame counts as tracked (``tracking_share``)."""
        self._note_frame(front)
        self.tracked_frames += bool(counted)
        result = self.localizer.finish(front, tracked)
        result.prior_used = "tracking"
        return result

    def _relocalize(self, front, stamp, outcome=None):
        """The profile's prior (the hierarchy) on a frame's :class:`~hierloc.localize.localizer.Front`."""
        localizer = self.localizer
        self._note_frame(front)
        result = localizer.finish(front, localizer.search_places(front) if outcome is None else outcome)
        result.prior_used = localizer.profile.localizer.prior
        self._retrieved(stamp)
        return result

    # --- the network off the critical path (issue 31 item 3) ---------------------------------------
    def _network_fits(self, setting) -> bool:
        """Whether a relocalization may wait for its own network: no governor (or a forced setting),
        no background worker, or the governor predicts a setting with the network fits the budget."""
        governor = self.governor
        if setting is not None or governor is None or self.check is None:
            return True
        return governor.network_fits()

    def _offpath_prior(self, predicted, setting, network_fits: bool | None = None):
        """Prior frames for a relocalization that need no network now, when the network does not fit
        the budget (else None: the network on the frame, as without a budget): the latest finished
        background check's retrieved frames if it ran within ``stream.background_prior_frames`` frames,
        then the keyframes covisible with the last consistent pose's inliers and those nearest to the
        predicted pose (or the last relocalized one), ``stream.background_widen`` times the tracked
        frames' numbers; with neither, an older check's frames (this stream's). None with nothing at all."""
        fits = self._network_fits(setting) if network_fits is None else network_fits
        if fits or self.check is None:
            return None
        self._take_check(wait=False)
        check = self.last_check if self.last_check is not None and self.last_check.generation == self.generation else None
        anchor = predicted if predicted is not None else (self.chain[-1].world_from_camera if self.chain else None)
        return offpath_prior_frames(self.localizer.map, self.config, check, self.frames, self.inlier_ids, anchor)

    def _relocalize_offpath(self, front, stamp):
        """A relocalization with prior frames that needed no network (:meth:`_offpath_prior`). Its pose
        is judged as any relocalization's (consistent with the motion model, or confirmed by a chain);
        then the network starts in the background on this frame (:meth:`_after_offpath`)."""
        localizer = self.localizer
        self._note_frame(front)
        result = localizer.finish(front, localizer.search_places(front))
        result.prior_used = "background"
        self.offpath_frames += 1
        self._offpath_job = (front.gray, self.frames, front.prior, stamp)
        self.retrieval_next = False  # the judgement decides (a failure or an unconfirmed pose: again)
        return result

    def _after_offpath(self, result) -> None:
        """After a background relocalization's judgement: the network in the background on its frame,
        so a later frame has a fresh prior (a failure, an unconfirmed pose) or the pose is checked (a
        consistent one with fewer than ``stream.min_inliers`` inliers, tracked from next). A consistent
        pose with enough inliers needs neither: the network would only take a core from the next
        tracked frames (2 cores: the network beside a tracked frame's features slows them)."""
        job, self._offpath_job = self._offpath_job, None
        if job is None or (result.consistent and result.num_inliers >= self.config.min_inliers):
            return
        gray, frame, prior, stamp = job
        if self.check.start(gray, frame, self.generation, prior):
            self.since_retrieval, self.retrieval_stamp = 0, stamp

    def _take_check(self, wait: bool) -> None:
        """Judge a finished background check: its retrieved frames share none with the tracked prior
        frames of the frame it ran on, so the next frame runs the hierarchy (step 1 (c)). A check
        started before a reset (another stream) is dropped unjudged."""
        verdict = None if self.check is None else self.check.take(wait)
        if verdict is None or verdict.generation != self.generation:
            return
        self.last_check = verdict
        if not verdict.agrees:
            log.debug("background check of frame %d: retrieved frames share none with the tracked ones", verdict.frame)
            self.retrieval_next = True

    def _on_motion(self, result, stamp: float, measured=None) -> bool:
        """Whether ``result``'s pose agrees with the motion model (what :meth:`_judge` calls consistent)."""
        return bool(result.success and self.motion and self.motion.agrees(result.world_from_camera, stamp, self.config, measured)[0])

    def _retrieved(self, stamp: float) -> None:
        self._due_check = None  # the network ran on the frame: its check is done
        self.since_retrieval, self.retrieval_stamp, self.retrieval_next = 0, stamp, False

    def _guide(self, predicted_world_from_camera, frames):
        camera_from_world = np.linalg.inv(predicted_world_from_camera)

        def guide(features, places, budget):
            if not places:
                return None
            points = places[0].point_indices if len(places) == 1 else np.unique(np.concatenate([p.point_indices for p in places]))
            place = Place(np.asarray(frames, np.int32), points)
            rung = getattr(budget, "rung", None)  # the governor's calibrated rung: its window too
            self.guided.radius = float(rung.search_radius_px) if rung is not None else float(self.config.search_radius_px)
            self.guided.prepare(features, camera_from_world)
            outcome = self.guided_search.run(features, [place], budget)
            due = second_pass_due(outcome, self.config, budget)
            self.second_passes_skipped += due is False  # a pose with enough inliers, the second pass not in the budget
            if due:
                # Again with the pose just found (ORB-SLAM's "track local map"): the windows now sit
                # where the points are, so the keypoints the prediction's error pushed out come back.
                self.guided.prepare(features, outcome.estimate.camera_from_world)
                self.guided.radius *= float(self.config.refine_radius_scale)  # the pose found is off by less
                self.refine_pose.seed = outcome.estimate.camera_from_world if self.config.refine_seeded else None
                again = self.refine_search.run(features, [place], budget)
                if again.estimate is not None and again.estimate.num_inliers >= outcome.estimate.num_inliers:
                    again.trials = outcome.trials + again.trials
                    again.tried += outcome.tried
                    outcome = again
            if outcome.estimate is None or not self._guided_stands(outcome.estimate.num_inliers, place, features, budget):
                return None  # too few: the full place search
            outcome.path = "guided"
            return outcome

        return guide

    def _guided_stands(self, inliers: int, place, features, budget) -> bool:
        """Whether a guided pose of ``inliers`` is the frame's: ``stream.min_inliers`` or more, or
        ``stream.budget_min_inliers`` or more where the frame's budget cannot afford the place search
        (``search_fits``; counted in :attr:`weak_guided_kept`)."""
        config = self.config
        if inliers >= config.min_inliers:
            return True
        fits = getattr(budget, "search_fits", None)
        if not config.budget_min_inliers or inliers < config.budget_min_inliers or fits is None:
            return False
        if fits(place.num_points, len(features)):
            return False
        self.weak_guided_kept += 1
        return True

    def _inlier_bar(self, setting: dict) -> int:
        """The inliers a pose needs to be tracked from and to confirm a chain (a flow frame keeps
        ``stream.min_inliers``: its tracks at 240 x 72 px drifted 5-9 cm with 50-90 inliers):
        ``stream.min_inliers``, or ``stream.budget_min_inliers`` (when lower and not 0) where a governor
        ran the frame with fewer pixels or keypoints than the profile's. The bar was set for the
        profile's frames; a budget that shrinks them shrinks the inliers too (kitti07 under half the
        free stream's p50: 240 x 72 frames at 500 keypoints gave 50-110 inliers, 0.3-4 cm off, and a
        chain of them confirmed only at its 57th frame, every frame relocalized until then)."""
        config = self.config
        low = int(config.budget_min_inliers)
        if self.governor is None or not low or low >= config.min_inliers or not setting:
            return int(config.min_inliers)
        limits = self.localizer.profile.features
        smaller = int(setting.get("resize_max", limits.resize_max)) < int(limits.resize_max)
        fewer = int(setting.get("max_keypoints", limits.max_keypoints)) < int(limits.max_keypoints)
        return low if smaller or fewer else int(config.min_inliers)

    def _judge(self, result, stamp: float, measured=None) -> None:
        """Consistency, confirmation, and the state the next frame starts from."""
        config = self.config
        if result.prior_used == "tracking":
            self.since_retrieval += 1
        consistent = False
        bar = self._inlier_bar(result.setting)
        if result.success:
            pose = StampedPose(stamp, np.asarray(result.world_from_camera, dtype=np.float64))
            keep = self.motion and self.without_consistent < config.max_inconsistent
            if keep:
                consistent, why = self.motion.agrees(pose.world_from_camera, stamp, config, measured)
                if not consistent:
                    log.debug("frame at %.3f s: %s", stamp, why)
            if consistent:
                self.chain, self.chain_evidence = [], []
                self.motion.add(pose)
            else:
                chained = self._odometry_prediction(self.chain[-1], stamp) if self.chain else None
                evidence = ChainEvidence.of(result, bar)
                if self.chain and agrees(pose.world_from_camera, stamp, self.chain[-2:], config, chained)[0]:
                    self.chain.append(pose)
                    self.chain_evidence.append(evidence)
                else:
                    self.chain, self.chain_evidence = [pose], [evidence]
                if len(self.chain) >= config.confirm and chain_confirms(self.chain_evidence[-config.confirm :], config):
                    consistent = True
                    self.motion.clear()
                    for confirmed in self.chain[-2:]:
                        self.motion.add(confirmed)
                    self.chain, self.chain_evidence = [], []
        if consistent:
            self.without_consistent = 0
            self.inlier_ids = None if result.inlier_point_ids is None else np.asarray(result.inlier_point_ids).copy()
            self.last_inliers = int(result.num_inliers)
            self._keep_tracks(result)
            # (a) a low-inlier frame: the hierarchy next, unless this one relocalized from the background
            # prior (the network is checking it now): then the next frame tracks from it, with the tracked
            # frames' guided search, rather than relocalize again at the setting that gave it few inliers;
            # nor after a relocalization with stream.relocalized_min_inliers: the hierarchy has just run on
            # this very frame, and on the next it finds what it found, at the network's cost
            weak = result.num_inliers < bar and result.prior_used != "background"
            if weak and (result.prior_used == "tracking" or result.num_inliers < int(config.relocalized_min_inliers)):
                self.retrieval_next = True
        else:
            self.without_consistent += 1
            self.flow_tracks = None  # a failed frame leaves no tracks: the next flow starts from a consistent pose
            self.retrieval_next = True  # (a) a failure, or a pose nothing may be tracked from
            if self.without_consistent >= config.max_inconsistent and self.motion:
                log.info("no consistent pose for %d frames: dropping the motion model (kidnapped?)", self.without_consistent)
                self.motion.clear()
                self.inlier_ids = None
        result.consistent = bool(consistent) if result.success else False
        if consistent:
            result.tracking_state = "tracking"
        elif self.motion or self.chain:
            result.tracking_state = "relocalizing"
        else:
            result.tracking_state = "lost"
