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
    from hierloc.localizer import Localizer
    localizer = Localizer(Map.load("map/"), load_profile("default"))
    result = localizer.localize(gray_image, camera)   # result.success, result.world_from_camera

All buffers (clustering tables, matching blocks, 2D/3D match arrays) are allocated in the
constructor from the profile, and the numba kernels are compiled (or loaded from the cache)
there too, so the first frame costs what the others do.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from .clustering import Place, make_clusterer
from .config import GovernorSetting
from .features import make_extractor, read_image, to_grayscale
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


def profile_descriptor_kind(features) -> str:
    """The map ``local_descriptor.kind`` a profile's ``features`` section matches."""
    if features.kind == "xfeat":
        return "xfeat"
    return "rootsift" if features.root_sift else "sift"


def _settings_of(kind: str) -> str:
    if kind == "xfeat":
        return "features.kind = 'xfeat'"
    return f"features.kind = 'sift', features.root_sift = {kind == 'rootsift'!r}"


def _shipped_profile_for(kind: str) -> str | None:
    """The first shipped profile (``default`` first) whose features match a map of ``kind``."""
    from .config import _shipped_names, load_profile

    for name in sorted(_shipped_names(), key=lambda n: n != "default"):
        try:
            if profile_descriptor_kind(load_profile(name).features) == kind:
                return name
        except ValueError:
            continue
    return None


# What the check compares, and why:
# - kind (sift / rootsift / xfeat: features.kind and features.root_sift): checked. The three live
#   in different spaces (XFeat's are not even of SIFT's dimension); L2 distances and the ratio test
#   between them mean nothing, so matching would silently degrade.
# - XFeat weights (local_descriptor.descriptor_space vs the graph's hierloc.descriptor_space):
#   checked; another network's descriptors are another space.
# - resize_max: not checked. Descriptors are scale-normalised (SIFT) or computed at the working
#   size either way (XFeat), and a map may be built at another resolution on purpose
#   (build.resize_max); only keypoint scales differ.
# - xfeat_input_scale and the map's descriptor_scales: not checked, as resize_max: they set the
#   scale the network sees, not the descriptor space (queries that see the scene smaller than the
#   keyframes did are what descriptor_scales are for).
# - max_keypoints, contrast_threshold, edge_threshold, detection_threshold, xfeat_subpixel: not
#   checked. They choose which keypoints are found and where (sub-pixel), not how a keypoint is
#   described (the map records them in local_descriptor.settings).
def check_map_descriptors(map, profile, descriptor_space: str | None = None) -> None:
    """Refuse (``ValueError``, naming both sides and a shipped profile that fits the map) a profile
    whose local features cannot be matched against the map's descriptors.

    The map's kind is its manifest's ``local_descriptor.kind`` (maps saved by any hierloc record
    it; older ones say ``sift``), else what ``metadata.build.features`` records; neither (an
    in-memory map made without them): unchecked. ``descriptor_space``: what the profile's XFeat
    graph says its descriptors come from, when known."""
    where = f"map {map.path}" if getattr(map, "path", None) else "the map"
    local = map.local_descriptor
    kind = local["kind"]
    built = ((getattr(map, "metadata", None) or {}).get("build") or {}).get("features")
    if kind is None and isinstance(built, dict) and ("kind" in built or "root_sift" in built):
        kind = "xfeat" if built.get("kind") == "xfeat" else ("rootsift" if built.get("root_sift") else "sift")
    wanted = profile_descriptor_kind(profile.features)
    if kind is not None and kind != wanted:
        fits = _shipped_profile_for(kind)
        use = f"--profile {fits}" if fits else f"a profile with {_settings_of(kind)}"
        raise ValueError(
            f"{where} holds {kind} descriptors ({local['dim']}-d {local['dtype']}; built with {_settings_of(kind)}) "
            f"but the profile {profile.name!r} has {_settings_of(wanted)}: its point descriptors cannot be matched; "
            f"localize with {use}, or rebuild the map with this profile (`hierloc map build --profile {profile.name}`)"
        )
    recorded = local.get("descriptor_space")
    if kind == "xfeat" and descriptor_space and recorded and recorded != descriptor_space:
        model = (local.get("settings") or {}).get("xfeat_model")
        built_with = f" (built with features.xfeat_model: {model})" if model else ""
        raise ValueError(
            f"{where} holds XFeat descriptors of {recorded}{built_with} but the profile {profile.name!r} "
            f"(features.xfeat_model: {profile.features.xfeat_model}) gives {descriptor_space}: use the map's "
            f"model, or rebuild the map with this model (`hierloc map build --profile {profile.name}`)"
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
    setting: dict = field(default_factory=dict)  # the knobs this frame ran with (see GovernorSetting)
    place_points: list = field(default_factory=list)  # points of each place tried, in the order tried (issue 18)
    # The pose's inlier matches (working-image pixels, map points) and the working camera they
    # are in: what a consumer needs for the pose covariance (hierloc.covariance).
    inlier_points_2d: np.ndarray | None = None
    inlier_points_3d: np.ndarray | None = None
    working_camera: object = None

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
            "place_points": [int(n) for n in self.place_points],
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
        self.extractor = make_extractor(profile.features, profile.retrieval)
        # SIFT's OpenCV threads (process-wide). 0 = auto: one thread when the network runs beside
        # it (one core each on a 2-core robot: measured fastest, hierloc-bench concurrency), else
        # OpenCV's default.
        sift_threads = int(profile.features.threads)
        if sift_threads == 0 and profile.localizer.concurrent and profile.localizer.prior == "retrieval":
            sift_threads = 1
        if sift_threads:
            cv2.setNumThreads(sift_threads)
        blas_threads = int(profile.matching.blas_threads)  # the same rule for matching's BLAS (config.py says why)
        if blas_threads == 0 and profile.localizer.concurrent and profile.localizer.prior == "retrieval":
            blas_threads = 1
        if blas_threads:
            threadpool_limits(blas_threads, user_api="blas")
        max_keypoints = int(profile.features.max_keypoints)
        self.clock = clock
        self.governor = None
        if profile.governor.enabled:
            from .governor import Governor

            self.governor = Governor(profile, clock=clock, with_network=profile.localizer.prior == "retrieval")
        max_prior = max(
            [profile.retrieval.num_prior_frames] + ([s.num_prior_frames for s in self.governor.settings] if self.governor else [])
        )
        self.clusterer = make_clusterer(map, profile.localizer, max(max_prior * 2, 32))
        if profile.features.kind == "xfeat" and self.governor is not None:
            sizes = sorted({int(s.resize_max) for s in self.governor.settings} - {int(profile.features.resize_max)})
            if sizes:
                raise ValueError(
                    f"profile {profile.name!r}: governor settings change resize_max to {sizes}, but XFeat runs "
                    f"fixed-size graphs (models/xfeat_WxH.onnx, {profile.features.resize_max} px wide): with "
                    f"features.kind: xfeat keep every governor setting at resize_max {profile.features.resize_max}"
                )
        space = None
        if profile.features.kind == "xfeat" and map.cameras:
            # the graph of the map's working size: creates its session now (not on the first frame)
            try:
                space = self.extractor.descriptor_space(map.cameras[0].width, map.cameras[0].height)
            except FileNotFoundError:
                space = None  # no graph for that size; a query of another size may still have one
        check_map_descriptors(map, profile, space)
        self.observation_matching = profile.matching.descriptors == "observations"
        self.matcher = Matcher(map, profile.matching, max_keypoints, max_frames=max(max_prior, 1))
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
        # One worker runs the retrieval network beside SIFT (ONNX Runtime and OpenCV release the GIL).
        self._prior_worker = ThreadPoolExecutor(1, "hierloc-prior") if profile.localizer.concurrent else None
        #: per-place records of the last frame when set to a list (hierloc-bench calibrate reads them):
        #: (epsilon, keypoints, place points, matches, RANSAC iterations, matching ms, pnp ms)
        self.place_log: list | None = None
        self._epsilon = float(profile.matching.epsilon)
        self._pose_iterations = 0
        self._overlap_job = None  # prior_overlap: the network job of the previous frame
        self._overlap_gray = None  # its own copy of the frame (the caller may reuse its buffer)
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
                query_index, point_index, distance = self.matcher(features.descriptors, points, self._epsilon)
                # PROSAC's order: the ratio-test quality; a matcher without it (a baseline's
                # FREAK matcher) gives its distances, smaller is better too.
                ratio = getattr(self.matcher, "last_ratio", distance)[: len(query_index)]
            n = min(len(query_index), capacity - count)
            if n <= 0:
                continue
            end = count + n
            np.take(features.keypoints, query_index[:n], axis=0, out=self._points_2d[count:end], mode="clip")
            np.take(self._points_xyz, point_index[:n], axis=0, out=self._points_3d[count:end], mode="clip")
            self._quality[count:end] = ratio[:n]
            count = end
        return count

    def _pose(self, features, num_matches: int, label: str, deadline, iterations: int | None = None):
        """(PoseEstimate passing the acceptance test, or None and why). ``iterations``: the
        frame's RANSAC cap (the governor's setting, or what the time left allows)."""
        config = self.profile.pose
        if iterations is not None and iterations != config.iterations:
            config = dataclasses.replace(config, iterations=int(iterations))
        self._pose_iterations = 0  # RANSAC iterations granted by the last call (for place_log)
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
        self._pose_iterations = int(estimate.iterations or config.iterations)
        if not estimate.success:
            return None, f"{label}: {estimate.reason}"
        if not accepted(estimate.num_inliers, num_matches, accept):
            return None, (
                f"{label}: pose rejected ({estimate.num_inliers} inliers of {num_matches} matches; "
                f"acceptance needs {accept.accept_min_inliers} and a ratio of {accept.accept_min_inlier_ratio})"
            )
        return estimate, ""

    def default_setting(self) -> GovernorSetting:
        """The profile's own knobs, as a setting (what runs without a governor)."""
        p = self.profile
        return GovernorSetting(
            num_prior_frames=int(p.retrieval.num_prior_frames),
            epsilon=float(p.matching.epsilon),
            resize_max=int(p.features.resize_max),
            max_keypoints=int(p.features.max_keypoints),
            max_places=int(p.localizer.max_places),
            pose_iterations=int(p.pose.iterations),
        )

    @property
    def num_prior_frames(self) -> int:
        return self.governor.setting.num_prior_frames if self.governor else int(self.profile.retrieval.num_prior_frames)

    @property
    def epsilon(self) -> float:
        return self.governor.setting.epsilon if self.governor else float(self.profile.matching.epsilon)

    def close(self) -> None:
        if self._prior_worker is not None:
            self._prior_worker.shutdown(wait=True)
            self._prior_worker = None

    def _prior(self, gray: np.ndarray, num: int) -> np.ndarray:
        if self.prior_source is None:
            raise ValueError(
                "the oracle prior needs the ground truth: compute it with "
                "hierloc.priors.oracle_prior_frames(map, world_from_camera, N) and pass prior_frames"
            )
        if self.profile.localizer.prior != "retrieval":
            return self.prior_source.prior_frames(gray, num)
        # Issue 18: more candidates than N when the clusterer picks N diverse ones (localizer.prior_candidates).
        return self.clusterer.select_prior(self.prior_source.prior_frames(gray, self.clusterer.num_candidates(num)), num)

    def _submit_overlap(self, gray: np.ndarray, num: int):
        # One buffer is enough: the previous job's result is always taken before the next is submitted.
        if self._overlap_gray is None or self._overlap_gray.shape != gray.shape:
            self._overlap_gray = np.empty_like(gray)
        own = self._overlap_gray
        np.copyto(own, gray)

        def job():
            frames = self._prior(own, num)
            return frames, dict(getattr(self.prior_source, "last_timings", None) or {})

        return self._prior_worker.submit(job)

    def localize(
        self, image: np.ndarray, camera, prior_frames=None, deadline: float | None = None, setting: GovernorSetting | None = None
    ) -> Result:
        """Localize one image (grayscale or BGR array, or an image file; ``camera`` describes it).

        ``prior_frames`` given (e.g. the oracle prior computed by an evaluation harness) are
        used as they are; otherwise the profile's prior source supplies N of them.
        ``deadline``: a value of ``self.clock`` (``time.perf_counter`` unless injected) after
        which no further place is tried and no further PnP round starts (the frame-budget hook
        for the governor); the place being tried when it passes still finishes. With the
        governor on, the deadline is its budget's, and a place predicted not to fit is not started.
        ``setting`` forces the knobs (N, ε, resolution, keypoints, places, RANSAC cap, stream
        overlap) for this frame; by default the governor chooses them, or the profile's are used.
        """
        if camera is None:
            raise ValueError("localize() needs the query camera (intrinsics of the image given)")
        if isinstance(image, (str, os.PathLike)):
            image = read_image(image, self.profile.features.max_image_pixels)
        profiler = self.profiler
        profiler.begin_frame()
        governor = self.governor if setting is None else None
        if setting is None:
            setting = governor.begin_frame() if governor is not None else self.default_setting()
        if governor is not None and deadline is None and governor.config.deadline:
            deadline = governor.deadline()
        num = int(setting.num_prior_frames)
        epsilon = self._epsilon = float(setting.epsilon)
        gray = to_grayscale(image)
        pending = None
        overlap = bool(setting.prior_overlap) and prior_frames is None and self._prior_worker is not None
        first_overlap = overlap and self._overlap_job is None
        if first_overlap:
            overlap = False  # the first frame: its own network beside SIFT, kept for the next frame
        if overlap:
            # This frame takes the previous frame's prior; its own network job runs beside the
            # whole frame and serves the next one.
            previous, self._overlap_job = self._overlap_job, None
        elif prior_frames is None and self._prior_worker is not None and self.prior_source is not None:
            if self._overlap_job is not None and not first_overlap:  # stale, and it reads our buffer
                self._overlap_job.result()
                self._overlap_job = None
            pending = self._prior_worker.submit(self._prior, gray, num)  # the network beside SIFT
        with profiler.stage("features"):
            if (setting.resize_max, setting.max_keypoints) == (self.profile.features.resize_max, self.profile.features.max_keypoints):
                features = self.extractor(gray, camera)  # any extractor (a baseline's) takes (image, camera)
            else:
                features = self.extractor(gray, camera, resize_max=setting.resize_max, max_keypoints=setting.max_keypoints)
        if overlap:
            prior, network_timings = previous.result()
            self._overlap_job = self._submit_overlap(gray, num)
            # the network ran beside the previous frame: only its global search is this frame's
            profiler.add_ms("global_search", float(network_timings.get("global_search", 0.0)))
        elif prior_frames is None:
            prior = pending.result() if pending is not None else self._prior(gray, num)
            for stage in ("network", "global_search"):
                value = (getattr(self.prior_source, "last_timings", None) or {}).get(stage)
                if value is not None:
                    profiler.add_ms(stage, float(value))
        else:
            prior = prior_frames
        prior = np.asarray(prior, dtype=np.int32).reshape(-1)
        if first_overlap:  # served to the next frame as if its network job had run beside this one
            self._overlap_job = Future()
            self._overlap_job.set_result((prior.copy(), {}))
        with profiler.stage("clustering"):
            places = self.clusterer(prior)
        max_places = setting.max_places or self.profile.localizer.max_places or len(places)
        places = places[:max_places]
        place_log = self.place_log
        if place_log is not None:
            place_log.clear()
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
            match_start = self.clock()
            with profiler.stage("matching"):
                num_matches = self._match(features, [p.prior_frames for p in places], [p.point_indices for p in places])
            iterations = setting.pose_iterations if governor is None else governor.pose_iterations(num_matches, setting.pose_iterations)
            pose_start = self.clock()
            estimate, reason = self._pose(features, num_matches, "pooled", deadline, iterations)
            if place_log is not None:
                points = sum(p.num_points for p in places)
                place_log.append(
                    (
                        epsilon,
                        len(features),
                        points,
                        num_matches,
                        self._pose_iterations,
                        (pose_start - match_start) * 1e3,
                        (self.clock() - pose_start) * 1e3,
                    )
                )
            if estimate is not None:
                best, best_place, best_matches = estimate, 0, num_matches
                # Copied now: the match buffers are reused by the next place (the pose covariance needs them).
                best_points = (self._points_2d[estimate.inliers], self._points_3d[estimate.inliers])
            places_for_frames = [Place(np.concatenate([p.prior_frames for p in places]), np.zeros(0, np.int32))]
        else:
            places_for_frames = places
            for place_index, place in enumerate(places):
                if deadline is not None and tried and self.clock() >= deadline:
                    reason = reason or "deadline passed"
                    reason = f"{reason}; deadline passed after {tried} place(s)"
                    break
                if governor is not None and not governor.place_fits(len(features), place.num_points, epsilon, tried):
                    reason = f"{reason or 'no valid pose'}; deadline: place {place_index} cannot fit in the budget"
                    break
                tried += 1
                match_start = self.clock()
                with profiler.stage("matching"):
                    num_matches = self._match(features, [place.prior_frames], [place.point_indices])
                iterations = int(setting.pose_iterations)
                if governor is not None:
                    iterations = governor.pose_iterations(num_matches, iterations)  # the time left
                pose_start = self.clock()
                estimate, why = self._pose(features, num_matches, f"place {place_index}", deadline, iterations)
                if place_log is not None:
                    place_log.append(
                        (
                            epsilon,
                            len(features),
                            place.num_points,
                            num_matches,
                            self._pose_iterations,
                            (pose_start - match_start) * 1e3,
                            (self.clock() - pose_start) * 1e3,
                        )
                    )
                if estimate is None:
                    reason = why
                    continue
                if best is None or estimate.num_inliers > best.num_inliers:
                    best, best_place, best_matches = estimate, place_index, num_matches
                    # Copied now: the match buffers are reused by the next place (the pose covariance needs them).
                    best_points = (self._points_2d[estimate.inliers], self._points_3d[estimate.inliers])
                if loop == "first":
                    break
        place_frames = places_for_frames[best_place].prior_frames.copy() if best is not None else np.zeros(0, np.int32)
        profiler.end_frame()
        timings = profiler.frame_ms()
        if governor is not None:
            governor.observe(timings)
        knobs = {
            "num_prior_frames": num,
            "epsilon": epsilon,
            "resize_max": int(setting.resize_max),
            "max_keypoints": int(setting.max_keypoints),
            "max_places": int(setting.max_places),
            "pose_iterations": int(setting.pose_iterations),
            "prior_overlap": bool(setting.prior_overlap),
        }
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
            setting=knobs,
            place_points=[p.num_points for p in places[:tried]],
            inlier_points_2d=best_points[0] if found else None,
            inlier_points_3d=best_points[1] if found else None,
            working_camera=features.camera if found else None,
        )
