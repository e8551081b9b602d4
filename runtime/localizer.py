"""The localizer: one query image + prior frames -> a 6-DoF pose (or a reason it failed).

Pipeline per frame (Sarlin et al. 2018, Fig. 2): SIFT on the query at the working resolution ->
N prior frames (retrieval, or given by the caller) -> covisibility clustering into places ->
for each place, in order: 2D-3D ratio-test matching against the place's points, then
P3P-RANSAC + refinement. The paper stops at the first place that gives a valid pose
(``localizer.stop_at_first_valid: true``); hloc tries every place and keeps the pose with the
most inliers (``false``).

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
from dataclasses import dataclass, field

import numpy as np

from .clustering import Clusterer
from .features import SiftExtractor, check_feature_settings, read_image, to_grayscale
from .matching import Matcher
from .pose import estimate_pose
from .priors import make_prior_source
from .profiler import Profiler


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
    def __init__(self, map, profile, prior_source=None, warm_up: bool = True):
        """``prior_source``: an object with ``prior_frames(image_gray, num)`` (and optionally
        ``last_timings``); default: the profile's ``localizer.prior``.

        Raises ``ValueError`` naming the reason when the profile's prior cannot run on this map
        (``retrieval`` without the model or without keyframe descriptors in the map) and no
        ``prior_source`` is given: refused here, not on every frame."""
        self.map = map
        self.profile = profile
        self.extractor = SiftExtractor(profile.features)
        max_keypoints = int(profile.features.max_keypoints)
        self.clusterer = Clusterer(map, max(profile.retrieval.num_prior_frames * 2, 32))
        self.matcher = Matcher(map, profile.matching, max_keypoints)
        self.profiler = Profiler(profile.profiler.window)
        self._points_2d = np.empty((max_keypoints, 2), dtype=np.float64)
        self._points_3d = np.empty((max_keypoints, 3), dtype=np.float64)
        self._points_xyz = map.points_xyz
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
        check_feature_settings(map, profile.features)
        self.governor = None
        if profile.governor.enabled:
            from .governor import Governor

            self.governor = Governor(profile)
        if warm_up:
            self.clusterer.warm_up()
            self.matcher.warm_up()

    @property
    def num_prior_frames(self) -> int:
        return self.governor.num_prior_frames if self.governor else int(self.profile.retrieval.num_prior_frames)

    @property
    def epsilon(self) -> float:
        return self.governor.epsilon if self.governor else float(self.profile.matching.epsilon)

    def localize(self, image: np.ndarray, camera, prior_frames=None) -> Result:
        """Localize one image (grayscale or BGR array, or an image file; ``camera`` describes it).

        ``prior_frames`` given (e.g. the oracle prior computed by an evaluation harness) are
        used as they are; otherwise the profile's prior source supplies N of them.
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
        config = self.profile.pose
        stop_first = self.profile.localizer.stop_at_first_valid
        best = None
        best_place = -1
        best_matches = 0
        tried = 0
        num_matches = 0
        reason = "no place: the prior frames observe no 3D points" if not places else ""
        if len(features) == 0:
            places, reason = [], "no keypoints in the query image"
        for place_index, place in enumerate(places[:max_places]):
            tried += 1
            with profiler.stage("matching"):
                query_index, point_index, _ = self.matcher(features.descriptors, place.point_indices, epsilon)
                num_matches = len(query_index)
                if num_matches >= config.min_inliers:
                    np.take(features.keypoints, query_index, axis=0, out=self._points_2d[:num_matches], mode="clip")
                    np.take(self._points_xyz, point_index, axis=0, out=self._points_3d[:num_matches], mode="clip")
            if num_matches < config.min_inliers:
                reason = f"place {place_index}: {num_matches} matches (< {config.min_inliers})"
                continue
            with profiler.stage("pnp"):
                estimate = estimate_pose(self._points_2d[:num_matches], self._points_3d[:num_matches], features.camera, config)
            if not estimate.success:
                reason = f"place {place_index}: {estimate.reason}"
                continue
            if best is None or estimate.num_inliers > best.num_inliers:
                best, best_place, best_matches = estimate, place_index, num_matches
            if stop_first:
                break
        place_frames = places[best_place].prior_frames.copy() if best is not None else np.zeros(0, np.int32)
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
