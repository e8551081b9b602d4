"""The hloc-style reference (issue 8): what a user comparing hierloc with hloc would run.

Given the same map and the same prior frames as hierloc, per query (hloc's ``localize_sfm``
without covisibility clustering):

1. RootSIFT on the query at the map's working resolution (hloc's ``sift`` conf uses RootSIFT);
2. mutual nearest neighbours + Lowe's ratio 0.8 against **every** keypoint of each prior
   keyframe (the keyframes' RootSIFT features are extracted once, before timing, as hloc reads
   them from its features file), keeping the matches whose keyframe keypoint is an observation
   of a map point;
3. the matches lifted to 3D through the map's observations and pooled over all prior frames, a
   (query keypoint, 3D point) pair once (hloc's ``pose_from_cluster``);
4. ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC + refinement) at hloc's 12 px,
   here on 640 px working images.

pycolmap is the optional extra ``[baselines]`` (x86 wheels only; the robot never needs it).
Without it :func:`available` says why and the benchmarks skip the method with that reason.
Timings: ``features`` (its RootSIFT), ``matching`` (2D-2D and lifting), ``pnp``, ``total``; no retrieval cost.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..features import SiftExtractor
from ..geometry import invert_pose
from ..images import read_image, to_grayscale
from ..localize.localizer import Result
from ..profiler import Profiler

MAX_ERROR_PX = 12.0  # hloc's localize_sfm default (ransac.max_error)
RATIO = 0.8


def available() -> tuple[bool, str]:
    try:
        import pycolmap  # noqa: F401
    except ImportError as error:
        return False, f"pycolmap is not installed ({error}); install the [baselines] extra (x86 only)"
    return True, ""


def _pycolmap_camera(camera):
    import pycolmap

    return pycolmap.Camera(model=camera.model, width=int(camera.width), height=int(camera.height), params=[float(p) for p in camera.params])


class HlocReference:
    """hloc-style localization against a hierloc map, the keyframe images at hand."""

    def __init__(self, map, keyframe_paths, profile, max_error_px: float = MAX_ERROR_PX):
        """``keyframe_paths``: the keyframe images, in map order; ``None``: match against the
        map's own observations (``keyframe_obs_descriptor``) instead of every keypoint of each
        keyframe, for callers without the images (``hierloc evaluate``): a laxer ratio test and
        mutual check than hloc's, since untriangulated keypoints are not there to compete."""
        ok, why = available()
        if not ok:
            raise RuntimeError(why)
        import pycolmap

        if keyframe_paths is None:
            self._init_from_map(map, profile, max_error_px)
            return
        if len(keyframe_paths) != map.num_keyframes:
            raise ValueError(f"{len(keyframe_paths)} keyframe images for {map.num_keyframes} keyframes")
        self.map = map
        build_features = (map.metadata.get("build") or {}).get("features") or {}
        features = replace(profile.features, root_sift=True)
        if "resize_max" in build_features:
            features = replace(
                features,
                resize_max=int(build_features["resize_max"]),
                contrast_threshold=float(build_features.get("contrast_threshold", features.contrast_threshold)),
                max_keypoints=int(build_features.get("max_keypoints", features.max_keypoints)),
            )
        self.extractor = SiftExtractor(features)
        self.profiler = Profiler(profile.profiler.window)
        self.options = pycolmap.AbsolutePoseEstimationOptions()
        self.options.ransac.max_error = float(max_error_px)
        self.refinement = pycolmap.AbsolutePoseRefinementOptions()
        self.keyframes = []  # (RootSIFT descriptors, point id per keypoint or -1)
        indptr = map.keyframe_obs_indptr
        lifted = 0
        for k, path in enumerate(keyframe_paths):
            image = read_image(path)
            feats = self.extractor(image, map.keyframe_camera_model(k))
            start, end = int(indptr[k]), int(indptr[k + 1])
            point_of = np.full(len(feats), -1, dtype=np.int64)
            if end > start and len(feats):
                # The map's observations are keypoints of this very extraction (same detector
                # and resolution): find each one's keypoint by position.
                obs_xy = np.asarray(map.keyframe_obs_xy[start:end], dtype=np.float64)
                distance = np.linalg.norm(feats.keypoints[None, :, :] - obs_xy[:, None, :], axis=2)
                nearest = distance.argmin(axis=1)
                close = distance[np.arange(len(obs_xy)), nearest] < 0.05
                point_of[nearest[close]] = map.keyframe_obs_point[start:end][close]
                lifted += int(close.sum())
            self.keyframes.append((feats.descriptors, point_of))
        self.lifted_fraction = lifted / max(map.num_observations, 1)

    def _init_from_map(self, map, profile, max_error_px: float) -> None:
        import pycolmap

        from ..features import root_sift

        if map.local_descriptor_kind == "xfeat":
            raise ValueError(
                "the hloc-style reference matches RootSIFT: without keyframe images it needs a SIFT map, this one holds XFeat descriptors"
            )
        if not map.has("keyframe_obs_descriptor"):
            raise ValueError("the hloc-style reference without keyframe images needs keyframe_obs_descriptor: rebuild the map")
        self.map = map
        build_features = (map.metadata.get("build") or {}).get("features") or {}
        features = replace(profile.features, root_sift=True)
        if "resize_max" in build_features:
            features = replace(features, resize_max=int(build_features["resize_max"]))
        self.extractor = SiftExtractor(features)
        self.profiler = Profiler(profile.profiler.window)
        self.options = pycolmap.AbsolutePoseEstimationOptions()
        self.options.ransac.max_error = float(max_error_px)
        self.refinement = pycolmap.AbsolutePoseRefinementOptions()
        indptr = map.keyframe_obs_indptr
        descriptors = np.asarray(map.keyframe_obs_descriptor)
        if map.local_descriptor_kind != "rootsift":
            descriptors = root_sift(descriptors)
        self.keyframes = [
            (descriptors[indptr[k] : indptr[k + 1]], np.asarray(map.keyframe_obs_point[indptr[k] : indptr[k + 1]], np.int64))
            for k in range(map.num_keyframes)
        ]
        self.lifted_fraction = 1.0

    def localize(self, image, camera, prior_frames) -> Result:
        import pycolmap

        from ..build.pairs import match_ratio_mutual

        profiler = self.profiler
        profiler.begin_frame()
        with profiler.stage("features"):
            features = self.extractor(to_grayscale(image), camera)
        prior = np.asarray(prior_frames, dtype=np.int32).reshape(-1)
        with profiler.stage("matching"):
            pairs = []
            for frame in prior:
                descriptors, point_of = self.keyframes[int(frame)]
                matches = match_ratio_mutual(features.descriptors, descriptors, RATIO)
                if len(matches):
                    points = point_of[matches[:, 1]]
                    keep = points >= 0
                    pairs.append(np.stack([matches[keep, 0], points[keep]], axis=1))
            pairs = np.unique(np.concatenate(pairs), axis=0) if pairs else np.zeros((0, 2), np.int64)
        num_matches = len(pairs)
        estimate = None
        if num_matches >= 4:
            with profiler.stage("pnp"):
                estimate = pycolmap.estimate_and_refine_absolute_pose(
                    features.keypoints[pairs[:, 0]],
                    np.asarray(self.map.points_xyz)[pairs[:, 1]],
                    _pycolmap_camera(features.camera),
                    self.options,
                    self.refinement,
                )
        profiler.end_frame()
        found = estimate is not None
        camera_from_world = None
        if found:
            camera_from_world = np.eye(4)
            camera_from_world[:3, :] = estimate["cam_from_world"].matrix()
        reason = "" if found else (f"{num_matches} matches" if num_matches < 4 else "pycolmap found no pose")
        return Result(
            success=found,
            world_from_camera=invert_pose(camera_from_world) if found else None,
            camera_from_world=camera_from_world,
            num_inliers=int(estimate["num_inliers"]) if found else 0,
            num_matches=num_matches,
            places_found=1,
            places_tried=1,
            prior_frames=prior.copy(),
            timings=profiler.frame_ms(),
            num_prior_frames=len(prior),
            epsilon=0.0,
            reason=reason,
            num_keypoints=len(features),
            place=0 if found else -1,
            place_frames=prior.copy() if found else np.zeros(0, np.int32),
        )


class HlocLocalizer:
    """``hierloc evaluate``'s ``hloc`` method: :class:`HlocReference` on the map's observations
    with the prior frames of the profile's prior source (retrieval, as ``mnv_sift``)."""

    def __init__(self, map, profile, keyframe_paths=None):
        from ..localize.priors import make_prior_source

        name = profile.localizer.prior if profile.localizer.prior != "oracle" else "retrieval"
        self.prior_source = make_prior_source(name, map, profile)  # ValueError/OSError when it cannot run
        self.num_prior_frames = int(profile.retrieval.num_prior_frames)
        self.reference = HlocReference(map, keyframe_paths, profile)

    def localize(self, image, camera) -> Result:
        gray = to_grayscale(image)
        frames = self.prior_source.prior_frames(gray, self.num_prior_frames)
        return self.reference.localize(gray, camera, frames)
