"""The localizer: one query image + prior frames -> a 6-DoF pose (or a reason it failed).

Pipeline per frame (Sarlin et al. 2018, Fig. 2): SIFT on the query at the working resolution ->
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
    from hierloc.localizer import Localizer
    localizer = Localizer(Map.load("map/"), load_profile("default"))
    result = localizer.localize(gray_image, camera)   # result.success, result.world_from_camera

All buffers (clustering tables, matching blocks, 2D/3D match arrays) are allocated in the
constructor from the profile, and the numba kernels are compiled (or loaded from the cache)
there too, so the first frame costs what the others do.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from .clustering import Clusterer, Place
from .features import SiftExtractor, check_feature_settings, read_image, to_grayscale
from .matching import Matcher
from .pose import estimate_pose
from .priors import make_prior_source
from .profiler import Profiler


def accepted(num_inliers: int, num_matches: int, config) -> bool:
    """The acceptance test of a pose (``localizer.accept_*``): enough inliers, and enough of the
    matches: a wrong place gives a pose that a few matches agree with by chance."""
    if num_inliers < config.accept_min_inliers:
        return False
    return num_matches > 0 and num_inliers >= config.accept_min_inlier_ratio * num_matches


def check_map_descriptors(map, profile) -> None:
    """Refuse a map whose local descriptors do not fit the profile, saying how to fix it."""
    where = map.path or "the map"
    # Maps saved by any hierloc record the kind (older ones: "sift"); unrecorded (None): unchecked.
    kind = getattr(map, "local_descriptor_kind", None)
    wanted = "rootsift" if profile.features.root_sift else "sift"
    if kind is not None and kind != wanted:
        raise ValueError(
            f"{where}: holds {kind} descriptors but the profile {profile.name!r} matches {wanted} "
            f"(features.root_sift: {str(profile.features.root_sift).lower()}); rebuild the map with this "
            "profile (`hierloc map build --profile ...`) or use a profile that fits the map"
        )
    if profile.matching.descriptors == "observations" and not map.has("keyframe_obs_descriptor"):
        raise ValueError(
            f"{where}: has no per-observation descriptors (keyframe_obs_descriptor; a map from an older "
            "hierloc), which matching.descriptors: observations needs: rebuild it with `hierloc map build` "
            "or `hierloc map import-colmap`, or use matching.descriptors: medoid"
        )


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
    place: int = -1  # index of the place that gave the pose
    place_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))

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
            "reason": self.reason,
        }


class Localizer:
    def __init__(self, map, profile, prior_source=None, warm_up: bool = True, clock=time.perf_counter):
        """``prior_source``: an object with ``prior_frames(image_gray, num)`` (and optionally
        ``last_timings``); default: the profile's ``localizer.prior``.

        Raises ``ValueError`` naming the reason when the profile's prior cannot run on this map
        (``retrieval`` without the model or without keyframe descriptors in the map) and no
        ``prior_source`` is given: refused here, not on every frame. ``clock``: seconds, for
        deadlines and the PnP time cap (tests inject one)."""
        self.map = map
        self.profile = profile
        self.extractor = SiftExtractor(profile.features)
        max_keypoints = int(profile.features.max_keypoints)
        self.clusterer = Clusterer(map, max(profile.retrieval.num_prior_frames * 2, 32))
        # the descriptor settings recorded at build time first (their message names both values)
        check_feature_settings(map, profile.features)
        check_map_descriptors(map, profile)
        self.observation_matching = profile.matching.descriptors == "observations"
        self.matcher = Matcher(map, profile.matching, max_keypoints, max_frames=max(profile.retrieval.num_prior_frames, 1))
        self.clock = clock
        self.profiler = Profiler(profile.profiler.window)
        # Pooled / per-observation matching can give a query keypoint several matches.
        self._points_2d = np.empty((max_keypoints * self.matcher.max_frames, 2), dtype=np.float64)
        self._points_3d = np.empty((max_keypoints * self.matcher.max_frames, 3), dtype=np.float64)
        self._points_xyz = map.points_xyz
        self._quality = np.empty(max_keypoints * self.matcher.max_frames, dtype=np.float32)
        self.prior_source = prior_source
        if prior_source is None:
            try:
                self.prior_source = make_prior_source(profile.localizer.prior, map, profile)
            except (ValueError, OSError) as error:
                raise ValueError(
                    f"prior {profile.localizer.prior!r} cannot run on this map: {error}; build the map with "
                    "keyframe global descriptors (hierloc map build computes them with the profile's retrieval model), use prior 'all' or "
                    "'oracle', or pass prior_source"
                ) from None
        self.governor = None
        if profile.governor.enabled:
            from .governor import Governor

            self.governor = Governor(profile)
        if warm_up:
            self.clusterer.warm_up()
            self.matcher.warm_up()

    def _match(self, features, frame_groups, point_groups) -> int:
        """Match the query against one place (or several, pooled) into the 2D/3D buffers;
        returns the number of matches (their ratio-test quality in ``self._quality``)."""
        count = 0
        capacity = len(self._points_2d)
        for frames, points in zip(frame_groups, point_groups):
            if self.observation_matching:
                query_index, point_index, _, ratio = self.matcher.match_frames(features.descriptors, frames)
            else:
                query_index, point_index, distance = self.matcher(features.descriptors, points, self.epsilon)
                # PROSAC's order: the ratio-test quality; a matcher without it (a baseline's
                # FREAK matcher) gives its distances, smaller is better too.
                ratio = getattr(self.matcher, "match_ratio", distance)[: len(query_index)]
            n = min(len(query_index), capacity - count)
            if n <= 0:
                continue
            end = count + n
            np.take(features.keypoints, query_index[:n], axis=0, out=self._points_2d[count:end], mode="clip")
            np.take(self._points_xyz, point_index[:n], axis=0, out=self._points_3d[count:end], mode="clip")
            self._quality[count:end] = ratio[:n]
            count = end
        return count

    def _pose(self, features, num_matches: int, label: str, deadline):
        """(PoseEstimate passing the acceptance test, or None and why)."""
        config = self.profile.pose
        accept = self.profile.localizer
        need = max(config.min_inliers, accept.accept_min_inliers, int(np.ceil(accept.accept_min_inlier_ratio * num_matches)))
        if num_matches < need:
            return None, f"{label}: {num_matches} matches (< {need})"
        with self.profiler.stage("pnp"):
            estimate = estimate_pose(
                self._points_2d[:num_matches],
                self._points_3d[:num_matches],
                features.camera,
                config,
                quality=self._quality[:num_matches],
                need=need,
                deadline=deadline,
                clock=self.clock,
            )
        if not estimate.success:
            return None, f"{label}: {estimate.reason}"
        if not accepted(estimate.num_inliers, num_matches, accept):
            return None, (
                f"{label}: pose rejected ({estimate.num_inliers} inliers of {num_matches} matches; "
                f"acceptance needs {accept.accept_min_inliers} and a ratio of {accept.accept_min_inlier_ratio})"
            )
        return estimate, ""

    @property
    def num_prior_frames(self) -> int:
        return self.governor.num_prior_frames if self.governor else int(self.profile.retrieval.num_prior_frames)

    @property
    def epsilon(self) -> float:
        return self.governor.epsilon if self.governor else float(self.profile.matching.epsilon)

    def localize(self, image: np.ndarray, camera, prior_frames=None, deadline: float | None = None) -> Result:
        """Localize one image (grayscale or BGR array, or an image file; ``camera`` describes it).

        ``prior_frames`` given (e.g. the oracle prior computed by an evaluation harness) are
        used as they are; otherwise the profile's prior source supplies N of them.
        ``deadline``: a value of ``self.clock`` (``time.perf_counter`` unless injected) after
        which no further place is tried and no further PnP round starts (the frame-budget hook
        for the governor); the place being tried when it passes still finishes.
        """
        if camera is None:
            raise ValueError("localize() needs the query camera (intrinsics of the image given)")
        if isinstance(image, (str, os.PathLike)):
            image = read_image(image, self.profile.features.max_image_pixels)
        profiler = self.profiler
        profiler.begin_frame()
        num = self.num_prior_frames
        epsilon = self.epsilon
        with profiler.stage("sift"):
            gray = to_grayscale(image)
            features = self.extractor(gray, camera)
        if prior_frames is None:
            if self.prior_source is None:
                raise ValueError(
                    "the oracle prior needs the ground truth: compute it with "
                    "hierloc.priors.oracle_prior_frames(map, world_from_camera, N) and pass prior_frames"
                )
            prior = self.prior_source.prior_frames(gray, num)
            for stage in ("network", "global_search"):
                value = (getattr(self.prior_source, "last_timings", None) or {}).get(stage)
                if value is not None:
                    profiler.add_ms(stage, float(value))
        else:
            prior = prior_frames
        prior = np.asarray(prior, dtype=np.int32).reshape(-1)
        with profiler.stage("clustering"):
            places = self.clusterer(prior)
        max_places = self.profile.localizer.max_places or len(places)
        places = places[:max_places]
        loop = self.profile.localizer.place_loop
        best = None
        best_place = -1
        best_matches = 0
        tried = 0
        num_matches = 0
        reason = "no place: the prior frames observe no 3D points" if not places else ""
        if len(features) == 0:
            places, reason = [], "no keypoints in the query image"
        if loop == "pooled" and places:
            # One PnP over the matches of every place (hloc's pose_from_cluster over all prior frames).
            tried = len(places)
            with profiler.stage("matching"):
                num_matches = self._match(features, [p.prior_frames for p in places], [p.point_indices for p in places])
            estimate, reason = self._pose(features, num_matches, "pooled", deadline)
            if estimate is not None:
                best, best_place, best_matches = estimate, 0, num_matches
            places_for_frames = [Place(np.concatenate([p.prior_frames for p in places]), np.zeros(0, np.int32))]
        else:
            places_for_frames = places
            for place_index, place in enumerate(places):
                if deadline is not None and tried and self.clock() >= deadline:
                    reason = reason or "deadline passed"
                    reason = f"{reason}; deadline passed after {tried} place(s)"
                    break
                tried += 1
                with profiler.stage("matching"):
                    num_matches = self._match(features, [place.prior_frames], [place.point_indices])
                estimate, why = self._pose(features, num_matches, f"place {place_index}", deadline)
                if estimate is None:
                    reason = why
                    continue
                if best is None or estimate.num_inliers > best.num_inliers:
                    best, best_place, best_matches = estimate, place_index, num_matches
                if loop == "first":
                    break
        place_frames = places_for_frames[best_place].prior_frames.copy() if best is not None else np.zeros(0, np.int32)
        profiler.end_frame()
        if self.governor is not None:
            self.governor.update(profiler)
        timings = profiler.frame_ms()
        found = best is not None
        return Result(
            success=found,
            world_from_camera=best.world_from_camera if found else None,
            camera_from_world=best.camera_from_world if found else None,
            num_inliers=best.num_inliers if found else 0,
            num_matches=best_matches if found else num_matches,
            places_found=len(places),
            places_tried=tried,
            prior_frames=prior.copy(),
            timings=timings,
            num_prior_frames=len(prior),
            epsilon=epsilon,
            reason="" if found else (reason or "no valid pose"),
            num_keypoints=len(features),
            place=best_place,
            place_frames=place_frames,
        )
