"""The localizer: one query image + prior frames -> a 6-DoF pose (or a reason it failed).

Pipeline per frame (Sarlin et al. 2018, Fig. 2): local features (SIFT or XFeat) on the query at the working resolution ->
N prior frames (retrieval, or given by the caller) -> covisibility clustering into places ->
for each place, in order: 2D-3D matching against the place's points (``matching.rule``: ratio
test, or ratio test + mutual check; ``matching.descriptors``: the points' medoid descriptors or
every observation of the place's keyframes), then PnP in RANSAC + refinement (``pose.solver``).
``localizer.place_loop``: ``first``, the paper: the first place whose pose passes the acceptance
test (``localizer.accept_*``) ends the search; ``best``: every place, the most inliers wins;
``pooled``: the matches of every place in one PnP (hloc's pose_from_cluster). A ``deadline``
given to :meth:`Localizer.localize` stops the loop (and further PnP rounds) once passed.

Five lines from a ROS node or a test harness::

    from hierloc.map import Map
    from hierloc.config import load_profile
    from hierloc.localize.localizer import Localizer
    localizer = Localizer(Map.load("map/"), load_profile("default"))
    result = localizer.localize(gray_image, camera)   # result.success, result.world_from_camera

All buffers (clustering tables, matching blocks, 2D/3D match arrays) are allocated in the
constructor from the profile, and the numba kernels are compiled (or loaded from the cache)
there too, so the first frame costs what the others do.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..config import GovernorSetting, Knobs
from ..features import Extractor, make_extractor
from ..formats.inputs import check_camera, query_image
from ..geometry import invert_pose
from ..images import read_image
from ..profiler import Profiler
from .clustering import Place, make_clusterer
from .compat import check_map_descriptors
from .governor import GovernedBudget, Governor, NoBudget
from .matching import Matcher, PlaceMatcher
from .places import Correspondences, PlaceSearch, SearchOutcome, check_places
from .pose import PoseStage, accepted, refine_pose
from .priors import PriorStage, make_first_pass, make_fusion, make_prior_source, shares_word_index


@dataclass
class Result:
    success: bool
    world_from_camera: np.ndarray | None  # 4x4 float64, see hierloc.geometry
    camera_from_world: np.ndarray | None
    num_inliers: int
    num_matches: int  # matches of the place that gave the pose (or of the last place tried)
    places_found: int
    places_tried: int
    prior_frames: np.ndarray  # int32 keyframe indices used, best first
    timings: dict[str, float]  # milliseconds per profiler stage
    num_prior_frames: int  # N used
    epsilon: float  # matching epsilon used
    reason: str = ""  # why it failed ("" on success)
    num_keypoints: int = 0
    place: int = -1  # index of the place that gave the pose (-1: none, or the pooled places)
    place_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    setting: dict = field(default_factory=dict)  # the knobs this frame ran with (hierloc.config.Knobs)
    trials: list = field(default_factory=list)  # hierloc.localize.places.Trial per matching + PnP attempt
    place_points: list = field(default_factory=list)  # points of each place tried, in the order tried (issue 18)
    path: str = ""  # what gave the pose: "places" (the hierarchy) or "direct" (every map point); "" on failure
    # The pose's inlier matches (working-image pixels, map points) and the working camera they
    # are in: what a consumer needs for the pose covariance (hierloc.localize.covariance).
    inlier_points_2d: np.ndarray | None = None
    inlier_points_3d: np.ndarray | None = None
    inlier_point_ids: np.ndarray | None = None  # their map point ids (the tracker's covisibility prior)
    working_camera: object = None
    # A stream's state (issue 19, hierloc.stream.tracking); a single frame has none of it: prior_used
    # "" (the record says the profile's prior), tracking_state and consistent None (not judged).
    prior_used: str = ""  # tracking, retrieval, oracle, all
    tracking_state: str | None = None  # tracking, relocalizing, lost
    consistent: bool | None = None
    predicted_from: str = "none"  # motion, odometry, none

    def to_dict(self) -> dict:
        """JSON-ready: poses as nested lists, arrays as lists of ints."""
        return {
            "success": self.success,
            "world_from_camera": None if self.world_from_camera is None else self.world_from_camera.tolist(),
            "camera_from_world": None if self.camera_from_world is None else self.camera_from_world.tolist(),
            "num_inliers": int(self.num_inliers),
            "num_matches": int(self.num_matches),
            "num_keypoints": int(self.num_keypoints),
            "places_found": int(self.places_found),
            "places_tried": int(self.places_tried),
            "place": int(self.place),
            "prior_frames": [int(f) for f in self.prior_frames],
            "num_prior_frames": int(self.num_prior_frames),
            "epsilon": float(self.epsilon),
            "timings_ms": {k: round(float(v), 3) for k, v in self.timings.items()},
            "setting": dict(self.setting),
            "path": self.path,
            "place_points": [int(n) for n in self.place_points],
            "reason": self.reason,
            "prior_used": self.prior_used,
            "tracking_state": self.tracking_state,
            "consistent": self.consistent,
            "predicted_from": self.predicted_from,
        }


@dataclass
class Front:
    """One frame's work before the place search (:meth:`Localizer.front`): the tracker's guided pass
    and a relocalization of the same frame share it (features extracted once)."""

    gray: np.ndarray
    features: object  # hierloc.features.Features
    budget: object  # the frame's NoBudget / GovernedBudget
    prior: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    places: list = field(default_factory=list)
    camera: object = None  # the query camera (a relocalization after the tracking rung extracts again)
    # features extracted at the stream's tracking rung, not the setting's (fewer keypoints, another size):
    # a relocalization of the frame extracts the setting's
    reduced: bool = False
    extracted: Knobs | None = None  # what the features ran with (None: the budget's knobs)
    rich: bool = False  # a frame on its own, extracted at the localizer's rich_keypoints (fewer than the setting's)
    verified: dict | None = None  # the re-rank's verified pose and matches (priors.verified_rerank), if any
    posed: object = None  # its outcome where that pose stands (Localizer._rerank_pose): no places were formed
    # the prior frames of the order the re-rank was given, where its verified pose reordered them (priors.PriorStage)
    unreranked: np.ndarray | None = None


def profile_prior_source(map, profile):
    """The profile's prior source on ``map``; ValueError naming why it cannot run there (a caller with
    work to do before its first frame, ``map update``'s features, asks first)."""
    prior = profile.localizer.prior
    try:
        return make_prior_source(prior, map, profile)
    except (ValueError, OSError) as error:
        raise ValueError(
            f"prior {prior!r} cannot run on this map: {error}; build the map with keyframe global descriptors "
            "(hierloc map build computes them with the profile's retrieval model), use prior 'all' or 'oracle', or pass prior_source"
        ) from None


class Localizer:
    def __init__(
        self,
        map,
        profile,
        prior_source=None,
        warm_up: bool = True,
        clock=time.perf_counter,
        extractor: Extractor | None = None,
        matcher: PlaceMatcher | None = None,
    ):
        """``prior_source``: an object with ``prior_frames(image_gray, num)`` (and optionally
        ``last_timings``); default: the profile's ``localizer.prior``. ``extractor`` (an
        :class:`~hierloc.features.Extractor`) and ``matcher`` (a :class:`~hierloc.localize.matching.PlaceMatcher`):
        the profile's by default; a baseline passes its own (FREAK).

        Raises ``ValueError`` naming the reason when the profile cannot run on this map (its
        local features do not fit the map's descriptors; ``retrieval`` without the model or
        without keyframe descriptors in the map and no ``prior_source``): refused here, not on
        every frame. ``clock``: seconds, for deadlines and the PnP time cap (tests inject one).
        Process-wide thread settings are the program's (:func:`hierloc.threads.configure_threads`)."""
        self.map = map
        self.profile = profile
        self.clock = clock
        self.governor = (
            Governor(profile, clock=clock, with_network=profile.localizer.prior == "retrieval") if profile.governor.enabled else None
        )
        rungs = self.governor.settings if self.governor else []
        max_prior = max([profile.retrieval.num_prior_frames] + [s.num_prior_frames for s in rungs])
        self.knobs = Knobs.of_profile(profile)
        self.extractor = extractor or make_extractor(profile.features, profile.retrieval)
        #: SIFT's contrast threshold of this localizer's frames (None: ``features.contrast_threshold``);
        #: a stream's tracker sets ``stream.contrast_threshold`` for every frame it localizes
        self.frame_contrast: float | None = None
        #: a tracked frame's keypoint cap below ``stream.max_keypoints`` (None: none), the tracker's
        #: ``stream.rich_max_keypoints`` after a pose with ``stream.rich_inliers`` inliers
        self.tracking_keypoints: int | None = None
        #: a frame on its own extracts at most this many keypoints (None: the setting's): ``features.rich_max_keypoints``
        #: after a pose with ``features.rich_inliers`` inliers (:meth:`_note_richness`); a stream's tracker turns
        #: :attr:`frames_on_their_own` off (its frames follow ``stream.rich_*``)
        self.rich_keypoints: int | None = None
        self.frames_on_their_own = True
        # a caller's frame (enter_frame): its start on ``clock`` (taken by open_frame) and in perf_counter_ns (close_frame)
        self._entered: float | None = None
        self._entered_ns: int | None = None
        if extractor is None:
            check_map_descriptors(map, profile, self._descriptor_space())
        self.clusterer = make_clusterer(map, profile.localizer, max(max_prior * 2, 32))
        max_keypoints = int(profile.features.max_keypoints)
        self.matcher = matcher or Matcher(map, profile.matching, max_keypoints, max_frames=max(max_prior, 1))
        self.profiler = Profiler(profile.profiler.window)
        # Pooled / per-observation matching can give a query keypoint several matches.
        correspondences = Correspondences(map.points_xyz, max_keypoints * max(max_prior, 1))
        pose = PoseStage(profile.pose, profile.localizer, self.profiler, clock)
        #: direct first: the map is small enough to be matched whole (localizer.direct_max_points)
        self.direct_first = 0 < map.num_points <= profile.localizer.direct_max_points
        fallback = profile.localizer.fallback == "direct"
        whole_map = None
        if self.direct_first or fallback:
            whole_map = Place(np.arange(map.num_keyframes, dtype=np.int32), np.arange(map.num_points, dtype=np.int32))
        self.search = PlaceSearch(self.matcher, pose, correspondences, profile.localizer.place_loop, self.profiler, whole_map, fallback)
        self._track_lengths = None  # the map's, for localizer.place_check_points (computed once, when used)
        self._no_prior = np.zeros(0, np.int32)  # direct first: no prior frames, no network
        self._checked_camera = None  # the last camera that passed hierloc.formats.inputs.check_camera
        # Retrieved candidates go through the clusterer's choice of N diverse prior frames (localizer.prior_candidates).
        select = self.clusterer if profile.localizer.prior == "retrieval" else None
        # retrieval.fusion / rerank (hierloc.localize.votes): the retrieval source's ranking reordered with the frame's own features
        # (the re-rank assigns the frame's words through the place matching's index: once a frame)
        fusion = make_fusion(map, profile, self.extractor.descriptor_dim, getattr(self.matcher, "index", None))
        source = prior_source or self._profile_prior_source()
        # retrieval.cascade: the thumbnail's candidates first, the network only for the frames they verify no pose for
        first = make_first_pass(map, profile, source, fusion, governed=self.governor is not None)
        retrieval = profile.retrieval
        cascade = (first, retrieval.cascade_min_inliers, retrieval.cascade_min_share, retrieval.cascade_prior_min_inliers)
        self.prior = PriorStage(source, profile.localizer.concurrent, select, fusion, *cascade)
        self._words_early = shares_word_index(fusion) and hasattr(self.matcher, "assign_words")
        if warm_up:
            self.clusterer.warm_up()
            self.matcher.warm_up()

    def _descriptor_space(self) -> str | None:
        """XFeat: the weights of the map camera's graph, creating its session now (not on the first frame)."""
        if self.profile.features.kind != "xfeat" or not self.map.cameras:
            return None
        from ..features.xfeat import MissingGraphError

        try:
            return self.extractor.descriptor_space(self.map.cameras[0].width, self.map.cameras[0].height)
        except MissingGraphError:
            return None  # no graph for that size; a query of another size may still have one

    def _profile_prior_source(self):
        return profile_prior_source(self.map, self.profile)

    @property
    def prior_source(self):
        return self.prior.source

    @property
    def num_prior_frames(self) -> int:
        return self.governor.setting.num_prior_frames if self.governor else self.knobs.num_prior_frames

    @property
    def epsilon(self) -> float:
        return self.governor.setting.epsilon if self.governor else self.knobs.epsilon

    def close(self) -> None:
        """Stop the prior worker thread (a replaced localizer: SIGHUP's reload)."""
        self.prior.close()

    def budget(self, setting=None, deadline: float | None = None, tracking: bool = False, given_prior: bool = False, started=None):
        """The frame's :class:`~hierloc.localize.governor.NoBudget` or :class:`~hierloc.localize.governor.GovernedBudget`:
        a forced ``setting`` (knobs or a governor rung) runs as given, with no governor; ``tracking``:
        a stream's tracked frame (the governor's tracking cost model); ``given_prior``: the frame's
        prior frames are given (no network runs: the governor's model without it); ``started``: a value of
        ``clock`` when the frame began (the governor's in-frame clock; None: now)."""
        if setting is not None:
            knobs = setting.to_knobs() if isinstance(setting, GovernorSetting) else setting
            return NoBudget(knobs, deadline, self.clock)
        if self.governor is not None:
            return GovernedBudget(self.governor, deadline, tracking, given_prior, started)
        return NoBudget(self.knobs, deadline, self.clock)

    def localize(self, image: np.ndarray, camera, prior_frames=None, deadline: float | None = None, setting=None, guide=None) -> Result:
        """Localize one image (grayscale or BGR array, or an image file; ``camera`` describes it).

        ``prior_frames`` given (e.g. the oracle prior computed by an evaluation harness) are
        used as they are; otherwise the profile's prior source supplies N of them.
        ``deadline``: a value of ``self.clock`` (``time.perf_counter`` unless injected) after
        which no further place is tried and no further PnP round starts (the frame-budget hook
        for the governor); the place being tried when it passes still finishes. With the
        governor on, the deadline is its budget's, and a place predicted not to fit is not started.
        ``setting`` (:class:`~hierloc.config.Knobs` or a governor rung) forces the knobs for this
        frame; by default the governor chooses them, or the profile's are used.
        ``guide`` (a stream's tracker, :mod:`hierloc.stream.tracking`): ``guide(features, places, budget)``
        searches the places first (guided matching with a predicted pose) and returns a
        :class:`~hierloc.localize.places.SearchOutcome` with a pose, or None for the full search.

        The same as :meth:`front`, :meth:`search_places` and :meth:`finish`: a caller that may search one
        frame twice (the tracker: guided, then relocalized) composes those and extracts once.
        """
        self._entered = None  # its own frame, from here (not a stream frame's that raised before its features)
        front = self.front(image, camera, prior_frames, deadline, setting, tracking=guide is not None)
        return self.finish(front, self.search_places(front, guide))

    def front(
        self,
        image,
        camera,
        prior_frames=None,
        deadline: float | None = None,
        setting=None,
        tracking: bool = False,
        opened=None,
        reduced: bool = False,
    ) -> Front:
        """A frame's work before the place search (checks, budget, local features, prior frames
        beside them, places), done once: the profiler's frame is open until :meth:`finish`.
        ``opened``: the frame's ``(gray, budget)`` from :meth:`open_frame` (a stream's flow frame
        that fell back to features): not checked or budgeted again. ``reduced``: a relocalization (the
        prior as the frame's, not tracked) whose features are extracted at the tracking rung's size
        (``stream.relocalize_at_rung``)."""
        gray, budget = opened if opened is not None else self.open_frame(image, camera, prior_frames, deadline, setting, tracking)
        knobs = budget.knobs
        given = self._no_prior if self.direct_first else prior_frames
        job = self.prior.start(gray, knobs.num_prior_frames, knobs.prior_overlap, given=given)
        if tracking or reduced:
            extract = self.tracking_knobs(knobs, budget.rung)
        else:
            extract = self._rich_knobs(knobs, setting is None and self.governor is None)
        with self.profiler.stage("features"):
            features = self.extractor(
                gray, camera, resize_max=extract.resize_max, max_keypoints=extract.max_keypoints, contrast_threshold=self.frame_contrast
            )
        rich = not (tracking or reduced) and extract != knobs
        front = Front(gray, features, budget, camera=camera, reduced=extract != knobs and not rich, extracted=extract, rich=rich)
        return self._with_prior(front, self._wait_prior(job, features, given is None and not tracking), job)

    def open_frame(self, image, camera, prior_frames=None, deadline: float | None = None, setting=None, tracking: bool = False):
        """A frame's checks, grayscale image and budget, the profiler's frame opened: ``(gray,
        budget)``, what :meth:`front` starts from (a stream's flow frame, :mod:`hierloc.stream.flow`,
        needs no more before its pose)."""
        if camera is None:
            raise ValueError("localize() needs the query camera (intrinsics of the image given)")
        if camera is not self._checked_camera:  # the one camera check of every path (issue 23)
            self._checked_camera = check_camera(camera, "localize(camera=...)")
        if isinstance(image, (str, os.PathLike)):
            image = read_image(image, self.profile.features.max_image_pixels)
        # None, wrong types and depths refused; uint16 scaled, not clipped; the size capped
        gray = query_image(image, self.profile.features.max_image_pixels)
        started, self._entered = self._entered, None  # a caller's frame (enter_frame) began before
        self.profiler.begin_frame(None if started is None else self._entered_ns)
        return gray, self.budget(setting, deadline, tracking=tracking, given_prior=prior_frames is not None, started=started)

    def enter_frame(self) -> None:
        """A caller's frame begins now: the next frame's total and its budget's clock count from here, the
        caller's own work before the localizer's included (a stream's tracker: its prediction, the tracking
        prior, the checks: 0.3-0.8 ms of a tracked frame, uncounted before; :meth:`close_frame` ends it)."""
        self._entered, self._entered_ns = self.clock(), time.perf_counter_ns()

    def close_frame(self, result: Result) -> Result:
        """The frame since :meth:`enter_frame` ends now: its total (``result.timings``, the profiler's)
        includes the caller's work after the pose too (a stream's judgement, its check's launch)."""
        entered_ns, self._entered, self._entered_ns = self._entered_ns, None, None
        if entered_ns is not None:
            total_ns = time.perf_counter_ns() - entered_ns
            self.profiler.amend_total(total_ns)
            result.timings["total"] = total_ns / 1e6
        return result

    def tracking_knobs(self, knobs: Knobs, rung=None) -> Knobs:
        """A tracked frame's extraction: ``knobs`` capped by the stream's tracking rung
        (``stream.max_keypoints`` / ``stream.resize_max``, 0: as ``knobs``; the keypoints also by
        :attr:`tracking_keypoints` when the tracker set it), or the governor's
        calibrated ``rung`` (a :class:`~hierloc.config.TrackingRung`) when it chose one: its own
        keypoints and size (0: the profile's, as calibrated), whatever the frame's setting."""
        if rung is not None:
            features = self.profile.features
            keypoints, size = rung.max_keypoints or features.max_keypoints, rung.resize_max or features.resize_max
            if (keypoints, size) == (knobs.max_keypoints, knobs.resize_max):
                return knobs
            return replace(knobs, max_keypoints=int(keypoints), resize_max=int(size))
        stream = self.profile.stream
        cap = min((c for c in (stream.max_keypoints, self.tracking_keypoints) if c), default=0)  # the lower, set ones
        keypoints = min(knobs.max_keypoints, cap or knobs.max_keypoints)
        size = min(knobs.resize_max, stream.resize_max or knobs.resize_max)
        if (keypoints, size) == (knobs.max_keypoints, knobs.resize_max):
            return knobs
        return replace(knobs, max_keypoints=keypoints, resize_max=size)

    def _rich_knobs(self, knobs: Knobs, free: bool) -> Knobs:
        """A frame on its own: ``knobs`` with at most :attr:`rich_keypoints` keypoints where ``free`` (neither a
        forced setting nor a governor's rung: those run as given). SIFT keeps the strongest keypoints, so the
        cap drops the weakest of a textured frame, whose predecessor posed with plenty to spare."""
        cap = self.rich_keypoints
        if not free or not self.frames_on_their_own or not cap or knobs.max_keypoints <= cap:
            return knobs
        return replace(knobs, max_keypoints=int(cap))

    def _note_richness(self, result: Result) -> None:
        """The next frame on its own extracts at most ``features.rich_max_keypoints`` after a pose with
        ``features.rich_inliers`` inliers (0: off); any other outcome lifts the cap."""
        features = self.profile.features
        rich = features.rich_inliers > 0 and result.success and result.num_inliers >= features.rich_inliers
        self.rich_keypoints = int(features.rich_max_keypoints) if rich and features.rich_max_keypoints > 0 else None

    def reprior(self, front: Front, prior_frames=None) -> Front:
        """The same frame (its features and budget, the profiler's frame still open) with the
        profile's prior instead (the network now, on this frame) or ``prior_frames`` (no network: the
        knobs the governor affords without it, :meth:`~hierloc.localize.governor.GovernedBudget.use_given_prior`):
        a tracked frame that failed, relocalized without extracting again when its features are at the
        knobs' working size with at least their keypoint budget (the record then says the features'
        budget); else (the stream's tracking rung at another size) the knobs' features are extracted now."""
        given = self._no_prior if self.direct_first else prior_frames
        extracted = front.extracted or front.budget.knobs
        if given is not None:  # no network now: the knobs the time left affords without it (the governor's)
            front.budget.use_given_prior()
        knobs = front.budget.knobs
        front.budget.relocalizing = True  # its time is not the tracking rung's (the governor's rung ratios)
        job = self.prior.start(front.gray, knobs.num_prior_frames, False, given=given)
        features = front.features
        if extracted.resize_max == knobs.resize_max and extracted.max_keypoints >= knobs.max_keypoints:
            if extracted.max_keypoints != knobs.max_keypoints:  # reused: what the features ran with
                knobs = front.budget.knobs = replace(knobs, max_keypoints=extracted.max_keypoints)
        else:  # the tracking rung's features are not the setting's (another size, fewer): the setting's, now
            with self.profiler.stage("features"):
                features = self.extractor(
                    front.gray,
                    front.camera,
                    resize_max=knobs.resize_max,
                    max_keypoints=knobs.max_keypoints,
                    contrast_threshold=self.frame_contrast,
                )
            extracted = knobs
        again = Front(front.gray, features, front.budget, camera=front.camera, extracted=extracted)
        return self._with_prior(again, self._wait_prior(job, features, given is None), job)

    def _wait_prior(self, job, features, retrieving: bool) -> np.ndarray:
        """The frame's prior frames (``job``'s), the frame's vocabulary words assigned first where the
        re-rank takes them from the place matching's index (:attr:`_words_early`): while the network may
        still run, not after it (issue 31). The assignment is the frame's either way (cached: the re-rank
        and the places reuse it), so results are identical; measured per frame, alternating frame by frame:
        tum_rpy total p50 41.7 -> 41.0 ms, kitti07 unchanged (its SIFT and network keep both cores busy)."""
        if retrieving and self._words_early and len(features):
            with self.profiler.stage("matching"):  # the place matching's vocabulary words, the re-rank's too
                self.matcher.assign_words(features.descriptors)
        return job.wait(self.profiler, features)

    def _with_prior(self, front: Front, prior: np.ndarray, job=None) -> Front:
        front.verified = getattr(job, "verified", None)
        front.prior = prior
        unreranked = getattr(job, "unreranked", None)
        front.unreranked = None if unreranked is None or np.array_equal(unreranked, prior) else unreranked
        # a frame whose re-rank pose stands forms no places (the corridor: clustering 2.5 ms p50 a frame)
        front.posed = self._rerank_pose(front)  # None without a verified re-rank pose
        if front.posed is not None:
            front.places = []
            return front
        front.places = self._places(prior, front.features, front.budget.knobs)
        if len(front.features) == 0:
            front.places = []
        return front

    def search_places(self, front: Front, guide=None):
        """The place search of a :class:`Front` (``guide`` first, as in :meth:`localize`): a
        :class:`~hierloc.localize.places.SearchOutcome`; the profiler's frame stays open."""
        features, places, budget = front.features, front.places, front.budget
        outcome = None
        if guide is not None and len(features):  # a direct-first map is tracked in the whole map
            outcome = guide(features, places or ([self.search.direct] if self.direct_first else []), budget)
        if outcome is None and self.direct_first and len(features):
            outcome = self.search.run_direct(features, budget)
        elif outcome is None:
            outcome = front.posed or self.search.run(features, places, budget)
            if front.unreranked is not None and self._unreranked_fallback and len(features) and self._weak(outcome):
                outcome = self._search_unreranked(front, outcome)
        if len(features) == 0:
            outcome.reason = "no keypoints in the query image"
        return outcome

    @property
    def _unreranked_fallback(self) -> bool:
        return self.frames_on_their_own and bool(self.profile.localizer.rerank_fallback)

    def _weak(self, outcome) -> bool:
        """No pose, or one under ``localizer.rerank_fallback_below_inliers`` inliers (0: only no pose)."""
        below = int(self.profile.localizer.rerank_fallback_below_inliers)
        return outcome.estimate is None or outcome.estimate.num_inliers < below

    def _search_unreranked(self, front: Front, first):
        """``localizer.rerank_fallback``: a frame on its own whose places, in the order of its re-rank's verified pose,
        gave no pose, or a weak one (:meth:`_weak`), searches the places of the order the re-rank was given, where the
        budget says a search fits; the pose with more inliers stands. A wrong verified pose (tum_rpy, a blurred frame:
        26 of 48 RANSAC inliers) moved the right keyframe (the network's first) out of the prior frames; on
        tum_rpy_split a weak one put a frame 10-12 cm off on 38 inliers. The frame's record then gives the prior frames
        and places of the pose kept and the places of both searches; a double failure keeps the first search's
        reason, extended."""
        features, budget = front.features, front.budget
        places = self._places(front.unreranked, features, budget.knobs)
        if not places or not budget.search_fits(sum(p.num_points for p in places), len(features)):
            return first
        second = self.search.run(features, places, budget)
        tried, trials = first.tried + second.tried, first.trials + second.trials
        if second.estimate is not None and (first.estimate is None or second.estimate.num_inliers > first.estimate.num_inliers):
            second.tried, second.trials = tried, trials
            front.prior, front.places = front.unreranked, places
            return second
        if first.estimate is None:
            first.reason = f"{first.reason or 'no valid pose'}; before the re-rank's order: {second.reason or 'no valid pose'}"
        first.tried, first.trials = tried, trials
        return first

    def _rerank_pose(self, front: Front):
        """The frame's pose from its re-rank (``localizer.rerank_pose_min_inliers``): the verified P3P pose refined
        on the re-rank's matches (those to the 50 candidates' points, each through the ratio test) as a seeded pass
        is, a :class:`~hierloc.localize.places.SearchOutcome` when accepted with that many inliers; else None (the
        place search). Its matches already cover the places: per frame 0-8 % faster on the shared maps,
        recall within a point where the bar holds (DECISIONS.md)."""
        verified, bar = front.verified, int(self.profile.localizer.rerank_pose_min_inliers)
        if verified is None or bar <= 0 or len(verified["point_ids"]) < bar:
            return None
        points_2d, points_3d, point_ids = verified["points_2d"], verified["points_3d"], verified["point_ids"]
        seed = invert_pose(verified["world_from_camera"])
        with self.profiler.stage("pnp"):
            estimate = refine_pose(points_2d, points_3d, front.features.camera, self.profile.pose, seed)
        if not estimate.success or estimate.num_inliers < bar or not accepted(estimate.num_inliers, len(point_ids), self.profile.localizer):
            return None
        inliers = estimate.inliers
        return SearchOutcome(
            estimate=estimate,
            place_frames=np.asarray(front.prior, dtype=np.int32).copy(),
            num_matches=len(point_ids),
            inliers_2d=points_2d[inliers],
            inliers_3d=points_3d[inliers],
            inlier_ids=point_ids[inliers],
            path="rerank",
        )

    def finish(self, front: Front, outcome) -> Result:
        """Close the profiler's frame (its timings: everything since :meth:`front`), tell the
        budget, and make the :class:`Result` of ``outcome`` on ``front``."""
        self.profiler.end_frame()
        timings = self.profiler.frame_ms()
        front.budget.observe(timings)
        budget = front.budget
        # what the features ran with
        if front.rich:
            knobs = front.extracted
        elif front.reduced:
            knobs = self.tracking_knobs(budget.knobs, getattr(budget, "rung", None))
        else:
            knobs = budget.knobs
        result = self._result(outcome, front.prior, front.places, front.features, knobs, timings)
        if self.frames_on_their_own:
            self._note_richness(result)
        return result

    def _places(self, prior: np.ndarray, features, knobs: Knobs) -> list:
        """The places of ``prior`` (clustered, checked), as many as the knobs and the profile allow."""
        with self.profiler.stage("clustering"):
            places = self._check_places(self.clusterer(prior), features, knobs)
        return places[: knobs.max_places or self.profile.localizer.max_places or len(places)]

    def _check_places(self, places, features, knobs: Knobs) -> list:
        """``localizer.place_check_points``: the places reordered by a cheap match count (issue 32);
        only with one descriptor per point (per-observation matching has no point subset to check)."""
        points = self.profile.localizer.place_check_points
        if points <= 0 or self.profile.matching.descriptors != "medoid" or len(features) == 0:
            return places
        if self._track_lengths is None:
            self._track_lengths = self.map.track_lengths()
        return check_places(places, features.descriptors, self.matcher, self._track_lengths, points, knobs.epsilon)

    def _result(self, outcome, prior, places, features, knobs: Knobs, timings) -> Result:
        estimate = outcome.estimate
        found = estimate is not None
        return Result(
            success=found,
            world_from_camera=estimate.world_from_camera if found else None,
            camera_from_world=estimate.camera_from_world if found else None,
            num_inliers=estimate.num_inliers if found else 0,
            num_matches=outcome.num_matches,
            places_found=len(places),
            places_tried=outcome.tried,
            prior_frames=prior.copy(),
            timings=timings,
            num_prior_frames=len(prior),
            epsilon=float(knobs.epsilon),
            reason="" if found else (outcome.reason or "no valid pose"),
            num_keypoints=len(features),
            place=outcome.place,
            place_frames=outcome.place_frames,
            setting=knobs.as_dict(),
            trials=outcome.trials,
            path=outcome.path,
            place_points=[p.num_points for p in places[: outcome.tried]],
            inlier_points_2d=outcome.inliers_2d,
            inlier_points_3d=outcome.inliers_3d,
            inlier_point_ids=outcome.inlier_ids,
            working_camera=features.camera if found else None,
        )
