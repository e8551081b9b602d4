"""Map building: triangulate a hierloc map from images with known poses, or import one.

``build_map(images, profile)`` runs, for keyframes ``(name, path, camera, world_from_camera)``:

1. local features per keyframe (``features.kind``: SIFT, or XFeat via :mod:`hierloc.features.xfeat`; the
   profile's features settings, at the profile's ``build.resize_max`` (:class:`hierloc.config.BuildConfig`)
   or else the query resolution ``features.resize_max``); the map
   stores each keyframe's camera at that working resolution, so its keypoints and its camera
   share one pixel frame;
2. pairs from the known poses: for each keyframe the ``num_pairs`` nearest camera centres among
   those whose optical axes are within ``max_view_angle_deg``; then, from those pairs' matches,
   each keyframe's scene depth, and ``num_wide_pairs`` more partners whose views overlap
   (``min_view_overlap``) with the baseline closest to ``wide_pair_angle_deg`` at that depth: a
   camera turning in place has nearest centres millimetres apart (issue 18: on tum_rpy 46k of 49k
   tracks died in the angle filter);
3. mutual nearest neighbours with Lowe's ratio test, kept when their Sampson distance to the
   epipolar geometry of the known relative pose is under ``epipolar_px``;
4. tracks: union-find over the verified matches, best descriptor distance first; a match that
   would put two keypoints of one image into one track is refused (that edge only, not the
   track: measured on herzjesu, dropping whole conflicting tracks lost 10 % of the matched
   keypoints);
5. per track, the two-view sample (rays at least ``min_triangulation_angle_deg`` apart) with the
   most inliers starts a point, and the observations it leaves out are tried again as further
   points (``max_points_per_track``: a track that chained two points splits instead of dying);
   then multi-view DLT, a few Gauss-Newton steps on the reprojection error, per-observation
   checks (cheirality, ``max_reprojection_px``) that drop bad observations and re-triangulate,
   and the triangulation-angle check on the whole track. The stats count what each rule dropped
   (``matches_refused_conflict``, ``tracks_without_point`` / ``tracks_too_narrow``,
   ``points_from_splits``, ``observations_dropped_reprojection``, ``points_dropped_angle``, ...);
6. the point's SIFT descriptor: the medoid of its observations' descriptors (the one with the
   smallest summed L2 distance to the others), as :mod:`hierloc.map` documents; with
   ``build.descriptor_scales`` (XFeat) also the medoid of its observations described on their
   keyframes shrunk by each factor (``points_descriptor_scaled``: XFeat is single-scale);
7. only with ``build.freak`` (an evaluation map's option, off by default): the point's FREAK
   descriptor (``points_freak``, for the Direct+FREAK baseline), computed at
   the SIFT keypoint of the medoid observation; FREAK cannot describe keypoints whose pattern
   leaves the image, so the next observation by medoid rank is used instead, and a point that
   no observation can describe is dropped (counted in the stats as ``points_without_freak``);
8. keyframe global descriptors, computed by the features task of each image, with their PCA
   (``hierloc.localize.retrieval.with_global_descriptor_arrays``) when the retrieval model is available
   (a warning, and a map without them, otherwise).

``build_map`` runs these steps as the tasks of :mod:`hierloc.build.graph` (per image, per pair,
per chunk of tracks) on an executor of :mod:`hierloc.build.executors` (in-process, a process pool, Ray),
with results in a work directory that makes a build resumable; the map is the same on any of them.
The in-memory functions here (``extract_keyframes``, ``pairs_and_matches``, ``tracks_and_points``,
``point_descriptors``) do the same steps in one process; the tests compare against them.
Tracks and triangulation (4-5) live in :mod:`hierloc.build.triangulation`, FREAK (7) in
:mod:`hierloc.features.freak`; :mod:`hierloc.build.import_colmap` converts an existing COLMAP reconstruction
instead; the ``hierloc map`` verbs are in :mod:`hierloc.cli.main`.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..config import BuildConfig, Profile, load_profile
from .executors import FAULT_ENV, Executor, call_task, make_executor, peak_rss_mb
from ..features import make_extractor
from ..features.freak import FREAK_BYTES, best_freak_observation, compute_freak, create_freak
from ..geometry import Camera, invert_pose
from ..images import read_image
from ..log import Progress, get_logger
from ..map import Map, local_descriptor_info
from ..localize.match_index import build_match_words
from .pairs import (
    Geometry,
    fundamental_from_poses,
    keyframe_depths,
    match_ratio_mutual,
    sampson_distance,
    select_pairs,
    select_wide_pairs,
    undistort_keypoints,
)
from ..localize.retrieval import GlobalDescriptorModel, with_global_descriptor_arrays
from .triangulation import build_tracks, filter_and_triangulate, medoid_ranks

logger = get_logger("build")


# --- features ------------------------------------------------------------------------------------
@dataclass
class _KeyframeFeatures:
    keypoints: np.ndarray  # float64 Nx2, hierloc pixels of the working image
    descriptors: np.ndarray  # uint8 Nx128
    camera: Camera  # working-resolution camera
    freak: np.ndarray | None  # uint8 Nx64
    freak_valid: np.ndarray | None  # bool N
    scaled: np.ndarray | None = None  # XFeat, build.descriptor_scales: float32 SxNx64


def extract_keyframes(images, extractor, with_freak: bool, progress: bool, scales=()) -> list[_KeyframeFeatures]:
    freak = create_freak() if with_freak else None
    bar = Progress(len(images), "features", progress)
    results = []
    for name, path, camera, _ in images:
        image = read_image(path, extractor.config.max_image_pixels)
        if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
            raise ValueError(f"{path}: image is {image.shape[1]}x{image.shape[0]} but its camera says {camera.width}x{camera.height}")
        # Resized here, by the extractor's rule, so that FREAK sees the very image SIFT saw.
        working = extractor.resize_to_working(image)
        features = extractor(working, camera)
        freak_descriptors = freak_valid = None
        if freak is not None:
            freak_descriptors, freak_valid = compute_freak(freak, working, features.keypoints, features.scales)
        scaled = extractor.describe_scaled(working, features.keypoints, scales) if scales else None
        results.append(_KeyframeFeatures(features.keypoints, features.descriptors, features.camera, freak_descriptors, freak_valid, scaled))
        bar.update()
    return results


# --- the stages of build_map --------------------------------------------------------------------
def match_pairs(keyframes, geometry: Geometry, pairs, config: BuildConfig, progress: bool, stats: dict) -> list:
    """Ratio + mutual matches of each pair, kept under the Sampson distance ``epipolar_px`` to the
    known relative pose: ``[(i, j, Mx2 keypoint indices, descriptor distances)]``."""
    bar = Progress(len(pairs), "matching", progress)
    matches = []
    for i, j in pairs:
        m, descriptor_distance = match_ratio_mutual(keyframes[i].descriptors, keyframes[j].descriptors, config.ratio, return_distance=True)
        stats["ratio_matches"] += len(m)
        if len(m):
            F = fundamental_from_poses(geometry.camera_from_world[i], geometry.K[i], geometry.camera_from_world[j], geometry.K[j])
            epipolar = sampson_distance(
                F,
                undistort_keypoints(keyframes[i].keypoints[m[:, 0]], keyframes[i].camera),
                undistort_keypoints(keyframes[j].keypoints[m[:, 1]], keyframes[j].camera),
            )
            verified = epipolar <= config.epipolar_px
            m, descriptor_distance = m[verified], descriptor_distance[verified]
        stats["verified_matches"] += len(m)
        if len(m):
            matches.append((int(i), int(j), m, descriptor_distance))
        bar.update()
    return matches


def pairs_and_matches(keyframes, geometry: Geometry, config: BuildConfig, progress: bool, stats: dict) -> list:
    """Stages 2-3: the nearest pairs matched first; their matches give each keyframe's scene depth,
    which picks the wide pairs (:func:`select_wide_pairs`), matched next."""
    pairs = select_pairs(geometry.world_from_camera, config.num_pairs, config.max_view_angle_deg)
    stats.update(pairs_nearest=int(len(pairs)), ratio_matches=0, verified_matches=0)
    matches = match_pairs(keyframes, geometry, pairs, config, progress, stats)
    wide = np.zeros((0, 2), dtype=np.int64)
    if config.num_wide_pairs > 0 and matches:
        depths = keyframe_depths(matches, keyframes, geometry.camera_from_world, geometry.centres)
        cameras = [kf.camera for kf in keyframes]
        every = select_wide_pairs(
            geometry.world_from_camera, cameras, depths, pairs, config.num_wide_pairs, config.wide_pair_angle_deg, config.min_view_overlap
        )
        nearest = {tuple(p) for p in pairs.tolist()}
        wide = np.array([p for p in every.tolist() if tuple(p) not in nearest], dtype=np.int64).reshape(-1, 2)
        matches += match_pairs(keyframes, geometry, wide, config, progress, stats)
    stats["pairs_wide"] = int(len(wide))
    stats["pairs"] = stats["pairs_nearest"] + stats["pairs_wide"]
    return matches


@dataclass
class _Observations:
    """The map's points and their observations (track ids 0..P-1)."""

    points: np.ndarray  # Px3, shifted world
    obs_track: np.ndarray
    obs_image: np.ndarray
    obs_global: np.ndarray  # index into the keyframes' concatenated keypoints

    def subset(self, has_point: np.ndarray) -> np.ndarray:
        """Keep the points where ``has_point``, renumbered; returns the kept-observation mask."""
        obs_keep, self.obs_track = renumber_points(has_point, self.obs_track)
        self.obs_image, self.obs_global = self.obs_image[obs_keep], self.obs_global[obs_keep]
        self.points = self.points[has_point]
        return obs_keep


def tracks_and_points(keyframes, geometry: Geometry, matches: list, config: BuildConfig, stats: dict) -> _Observations:
    """Stages 4-5: tracks from the verified matches, triangulated and filtered."""
    offsets = np.concatenate([[0], np.cumsum([len(kf.keypoints) for kf in keyframes])]).astype(np.int64)
    obs_track, obs_image, obs_keypoint, conflicts = build_tracks(offsets, matches)
    stats.update(matches_refused_conflict=int(conflicts), tracks=int(obs_track.max()) + 1 if len(obs_track) else 0)
    stats["track_observations"] = int(len(obs_track))
    all_pinhole_xy = np.concatenate([undistort_keypoints(kf.keypoints, kf.camera) for kf in keyframes]) if offsets[-1] else np.zeros((0, 2))
    obs_global = offsets[obs_image] + obs_keypoint
    obs_track, points, keep, valid_track, counts = filter_and_triangulate(
        obs_track, obs_image, all_pinhole_xy[obs_global], geometry.camera_from_world, geometry.K, geometry.centres, config
    )
    stats.update(counts)
    observations = _Observations(points, obs_track[keep], obs_image[keep], obs_global[keep])
    observations.obs_track = np.cumsum(valid_track)[observations.obs_track] - 1
    observations.points = points[valid_track]
    return observations


def point_descriptors(keyframes, observations: _Observations, with_freak: bool, scales: list, dim: int, stats: dict) -> dict:
    """Stages 6-7: per point the medoid descriptor (and per scale), FREAK at the best-ranked
    observation FREAK can describe; points without one are dropped here (``points_without_freak``)."""
    all_desc = np.concatenate([kf.descriptors for kf in keyframes]) if keyframes else np.zeros((0, dim), np.float32)
    ranks = medoid_ranks(observations.obs_track, all_desc[observations.obs_global], len(observations.points))
    out = {"points_freak": None, "points_descriptor_scaled": None}
    stats["points_without_freak"] = 0
    if with_freak:
        obs_freak = np.concatenate([kf.freak for kf in keyframes])[observations.obs_global]
        obs_valid = np.concatenate([kf.freak_valid for kf in keyframes])[observations.obs_global]
        out["points_freak"], has, obs_keep = points_freak(observations.obs_track, ranks, obs_valid, obs_freak)
        stats["points_without_freak"] = int((~has).sum())
        observations.subset(has)
        ranks = ranks[obs_keep]
    num_points = len(observations.points)
    medoid = np.zeros(num_points, dtype=np.int64)
    medoid[observations.obs_track[ranks == 0]] = np.flatnonzero(ranks == 0)
    out["points_descriptor"] = all_desc[observations.obs_global[medoid]] if num_points else np.zeros((0, dim), np.float32)
    out["obs_descriptor"] = all_desc[observations.obs_global]
    if scales:
        # Per scale, the medoid of the observations' descriptors at that scale (step 6 per scale).
        all_scaled = np.concatenate([kf.scaled for kf in keyframes], axis=1)
        out["points_descriptor_scaled"] = np.zeros((len(scales), num_points, dim), np.float32)
        for index in range(len(scales)):
            scaled_obs = all_scaled[index][observations.obs_global]
            scaled_ranks = medoid_ranks(observations.obs_track, scaled_obs, num_points)
            out["points_descriptor_scaled"][index, observations.obs_track[scaled_ranks == 0]] = scaled_obs[scaled_ranks == 0]
    return out


def working_cameras(keyframes) -> tuple[list[Camera], np.ndarray]:
    """The distinct working cameras and each keyframe's index into them."""
    cameras: list[Camera] = []
    keyframe_camera = []
    for kf in keyframes:
        if kf.camera not in cameras:
            cameras.append(kf.camera)
        keyframe_camera.append(cameras.index(kf.camera))
    return cameras, np.array(keyframe_camera, dtype=np.int32)


# --- the entry function --------------------------------------------------------------------------
def build_map(
    images,
    profile: Profile | None = None,
    units: str = "metres",
    progress: bool = True,
    retrieval: bool = True,
    config: BuildConfig | None = None,
    workers: int | None = 1,
    executor: str | Executor = "local",
    work_dir=None,
    ray_address: str | None = None,
) -> tuple[Map, dict]:
    """Triangulate a map from ``[(name, image path, Camera, world_from_camera)]`` -> (Map, stats).

    The stages run as tasks (:mod:`hierloc.build.graph`) on ``executor``: ``"local"`` with
    ``workers`` processes (1: in this process; None: every core), ``"ray"`` (``ray_address``:
    None starts a local Ray, ``"auto"`` joins a running one), or an :class:`hierloc.build.executors.Executor`.
    The map is the same on any of them. ``work_dir`` keeps every finished task's result: a build
    started again with it redoes only what is missing (a temporary folder otherwise).
    The stats count what each stage kept and each rule dropped (also in ``metadata.build.stats``)."""
    from .graph import run_graph

    started = time.perf_counter()
    profile = profile or load_profile("default")
    config = config or profile.build
    images = [(str(n), Path(p), c, np.asarray(T, dtype=np.float64)) for n, p, c, T in images]
    if not images:
        raise ValueError("build_map: no images")
    features_config = profile.features
    if config.resize_max is not None:
        features_config = replace(features_config, resize_max=int(config.resize_max))
    extractor = make_extractor(features_config, profile.retrieval)
    # FREAK (the Direct+FREAK baseline) describes SIFT keypoints; an XFeat map has none
    with_freak = config.freak and features_config.kind == "sift"
    scales = [float(v) for v in config.descriptor_scales]
    if scales and features_config.kind != "xfeat":
        raise ValueError("build.descriptor_scales applies to XFeat maps only (SIFT is scale-invariant already)")
    model_info = _retrieval_model_info(profile) if retrieval else None
    stats: dict = {"keyframes": len(images)}
    if ray_address and work_dir is None:
        logger.warning("--ray-address without --work: tasks on other machines cannot read this machine's temporary folder")
    own_executor = not isinstance(executor, Executor)
    runner = make_executor(executor, workers, ray_address, progress=progress) if own_executor else executor
    stats.update(runner.describe())
    try:
        with tempfile.TemporaryDirectory(prefix="hierloc-build-") as temporary:
            work = Path(work_dir) if work_dir is not None else Path(temporary)
            graph = run_graph(
                images, features_config, profile.retrieval, config, with_freak, scales, model_info is not None, runner, work, stats
            )
            t0 = time.perf_counter()
            built = call_task(
                "assembly",
                _assemble,
                (images, graph, extractor, features_config, config, with_freak, scales, units, stats),
                os.environ.get(FAULT_ENV),
            )
    finally:
        if own_executor:
            runner.close()
    if model_info is not None:
        built = with_global_descriptor_arrays(built, graph.global_descriptors, model_info, profile.retrieval)
    if config.match_words and built.num_points:
        t_words = time.perf_counter()
        words, points_word = build_match_words(built.points_descriptor, config.match_words)
        built = built.with_arrays(match_words=words, points_word=points_word)
        stats.update(match_words=len(words), match_words_s=round(time.perf_counter() - t_words, 3))
    stats["assembly_s"] = round(time.perf_counter() - t0, 3)
    stats.update(runner.report(), driver_peak_rss_mb=round(peak_rss_mb(), 1))
    return built, finish_stats(built, stats, started)


def _retrieval_model_info(profile: Profile):
    """The retrieval model's info, or None (a warning) when there is no model: the map is still
    usable with prior ``all``."""
    try:
        return GlobalDescriptorModel(profile.retrieval).info
    except FileNotFoundError as error:
        logger.warning("no keyframe global descriptors (%s); the map is saved without them", error)
        return None


def _assemble(
    images, graph, extractor, features_config, config: BuildConfig, with_freak: bool, scales: list, units: str, stats: dict
) -> Map:
    """Stage 6: per point the medoid descriptor (and per scale), FREAK at the best-ranked
    observation FREAK can describe (points without one dropped: ``points_without_freak``), the map."""
    from .graph import feature_dtype, gather_observations

    obs = graph.observations
    names = ("descriptors", "keypoints") + (("freak", "freak_valid") if with_freak else ()) + (("scaled",) if scales else ())
    gathered = gather_observations(graph.feature_files, obs["obs_image"], obs["obs_keypoint"], names)
    for name in names:  # no observations: empty arrays of the files' dtypes
        if name not in gathered:
            dtype, shape = feature_dtype(graph.feature_files, name)
            gathered[name] = np.zeros((shape[0], 0, *shape[2:]) if name == "scaled" else (0, *shape[1:]), dtype=dtype)
    obs_track, obs_image, points = obs["obs_track"], obs["obs_image"], obs["points"]
    obs_desc, obs_xy = gathered["descriptors"], gathered["keypoints"]
    obs_scaled = gathered.get("scaled")
    ranks = medoid_ranks(obs_track, obs_desc, len(points))
    freak_descriptors = None
    stats["points_without_freak"] = 0
    if with_freak:
        freak_descriptors, has, obs_keep = points_freak(obs_track, ranks, gathered["freak_valid"], gathered["freak"])
        stats["points_without_freak"] = int((~has).sum())
        _, obs_track = renumber_points(has, obs_track)
        obs_image, obs_xy, obs_desc, ranks, points = obs_image[obs_keep], obs_xy[obs_keep], obs_desc[obs_keep], ranks[obs_keep], points[has]
    num_points = len(points)
    dim = extractor.descriptor_dim
    medoid = np.zeros(num_points, dtype=np.int64)
    medoid[obs_track[ranks == 0]] = np.flatnonzero(ranks == 0)
    points_descriptor = obs_desc[medoid] if num_points else np.zeros((0, dim), obs_desc.dtype)
    scaled = None
    if scales:
        if with_freak:
            obs_scaled = obs_scaled[:, obs_keep]
        # Per scale, the medoid of the observations' descriptors at that scale.
        scaled = np.zeros((len(scales), num_points, dim), np.float32)
        for index in range(len(scales)):
            scaled_ranks = medoid_ranks(obs_track, obs_scaled[index], num_points)
            scaled[index, obs_track[scaled_ranks == 0]] = obs_scaled[index][scaled_ranks == 0]
    cameras, keyframe_camera = working_cameras([_Working(c) for c in graph.cameras_working])
    built = Map.from_observations(
        keyframe_names=[name for name, _, _, _ in images],
        cameras=cameras,
        keyframe_camera=keyframe_camera,
        keyframe_world_from_camera=np.stack([T for _, _, _, T in images]),
        points_xyz=points + graph.origin,
        points_descriptor=points_descriptor,
        obs_keyframe=obs_image,
        obs_point=obs_track,
        obs_xy=obs_xy,
        units=units,
        metadata={
            "build": {"config": asdict(config), "features": asdict(features_config)},
            "local_descriptor": local_descriptor_info(
                extractor.descriptor_kind,
                extractor.descriptor_space(graph.cameras_working[0].width, graph.cameras_working[0].height),
                asdict(features_config),
                scales,
            ),
        },
        obs_descriptor=obs_desc if config.observation_descriptors else None,
        points_freak=freak_descriptors,
        points_descriptor_scaled=scaled,
    )
    stats.update(map_stats(built), working_cameras=[c.to_string() for c in cameras])
    return built


@dataclass
class _Working:
    camera: Camera


# --- helpers shared with hierloc.build.import_colmap ---------------------------------------------------
def renumber_points(has_point: np.ndarray, obs_point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop the points where ``has_point`` is False: (mask of the observations kept, their point
    ids renumbered 0..P'-1 in the old order)."""
    obs_keep = has_point[obs_point]
    return obs_keep, (np.cumsum(has_point) - 1)[obs_point[obs_keep]]


def points_freak(obs_point, ranks, obs_valid, obs_freak) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's FREAK at its best-ranked describable observation (step 7) -> (FREAK of the
    points that have one, has per point, mask of the observations of those points)."""
    first, has = best_freak_observation(obs_point, ranks, obs_valid)
    descriptors = obs_freak[first[has]] if len(first) else np.zeros((0, FREAK_BYTES), np.uint8)
    return descriptors.reshape(-1, FREAK_BYTES), has, has[obs_point]


def map_stats(built: Map) -> dict:
    """Size and precision of a built or imported map: points, observations, track length and
    the reprojection error of every observation (:func:`reprojection_errors`)."""
    errors = reprojection_errors(built)
    tracks = built.track_lengths()
    return {
        "points": built.num_points,
        "observations": built.num_observations,
        "points_per_keyframe": round(built.num_points / max(built.num_keyframes, 1), 3),
        "mean_track_length": float(tracks.mean()) if len(tracks) else 0.0,
        "median_reprojection_error_px": float(np.median(errors)) if len(errors) else float("nan"),
        "mean_reprojection_error_px": float(np.mean(errors)) if len(errors) else float("nan"),
    }


def finish_stats(built: Map, stats: dict, started: float) -> dict:
    """Adds the total time and stores the stats (less the camera strings) in ``metadata.build``."""
    stats["build_time_s"] = round(time.perf_counter() - started, 3)
    built.metadata.setdefault("build", {})["stats"] = json_stats({k: v for k, v in stats.items() if k != "working_cameras"})
    return stats


def json_stats(stats: dict) -> dict:
    # NaN (no observations) is not JSON: the manifest stores null instead.
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in stats.items()}


def reprojection_errors(built: Map) -> np.ndarray:
    """Per observation (keyframe-major order), the distance in pixels between the keypoint and
    its point projected with the keyframe's camera (OpenCV's distortion model)."""
    errors = np.zeros(built.num_observations)
    indptr = built.keyframe_obs_indptr
    for k in range(built.num_keyframes):
        start, end = int(indptr[k]), int(indptr[k + 1])
        if start == end:
            continue
        camera = built.keyframe_camera_model(k)
        camera_from_world = invert_pose(built.keyframe_world_from_camera[k])
        rvec, _ = cv2.Rodrigues(camera_from_world[:3, :3])
        # cv2 adds no pixel offset: with hierloc's K it projects to hierloc pixels directly.
        projected, _ = cv2.projectPoints(
            np.asarray(built.points_xyz[built.keyframe_obs_point[start:end]], dtype=np.float64),
            rvec,
            camera_from_world[:3, 3],
            camera.K,
            camera.distortion,
        )
        errors[start:end] = np.linalg.norm(projected[:, 0] - built.keyframe_obs_xy[start:end], axis=1)
    return errors


def build_map_from_colmap(model_dir, images_dir, profile: Profile | None = None, **kwargs) -> tuple[Map, dict]:
    """``build_map`` on the registered images of a COLMAP model (its points3D are ignored)."""
    from ..formats.colmap import read_model
    from ..formats.inputs import inside_folder

    model = read_model(model_dir)
    images_dir = Path(images_dir)
    # image names stay inside --images (no ../, not absolute), as replay's query names (issue 23)
    images = [
        (image.name, inside_folder(images_dir, image.name, "--images"), model.cameras[image.camera_id], image.world_from_camera)
        for _, image in sorted(model.images.items())
    ]
    return build_map(images, profile, **kwargs)
