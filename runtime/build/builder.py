"""Map building: triangulate a hierloc map from images with known poses, or import one.

``build_map(keyframes, profile)`` runs, for :class:`hierloc.map.Keyframe` s (an image, its camera, its known pose):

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
with results in a work directory that makes a build resumable; the map is the same on any of them
(the tests hold a recorded build's array hashes to it, ``tests/build/recorded_builds.json``).
Tracks and triangulation (4-5) live in :mod:`hierloc.build.triangulation`, FREAK (7) in
:mod:`hierloc.features.freak`; :mod:`hierloc.build.import_colmap` converts an existing COLMAP reconstruction
instead; the ``hierloc map`` verbs are in :mod:`hierloc.cli.main`.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np

from ..config import BuildConfig, Profile, load_profile
from ..features import make_extractor
from ..features.freak import FREAK_BYTES, best_freak_observation
from ..geometry import Camera, invert_pose
from ..localize.match_index import build_match_words
from ..localize.retrieval import GlobalDescriptorModel, with_global_descriptor_arrays
from ..log import get_logger
from ..map import Keyframe, Map, keyframe_list, local_descriptor_info
from .executors import FAULT_ENV, Executor, call_task, make_executor, peak_rss_mb
from .triangulation import medoid_ranks

logger = get_logger("build")


# --- the entry function --------------------------------------------------------------------------
def working_cameras(cameras: list[Camera]) -> tuple[list[Camera], np.ndarray]:
    """The distinct working cameras and each keyframe's index into them."""
    distinct: list[Camera] = []
    keyframe_camera = []
    for camera in cameras:
        if camera not in distinct:
            distinct.append(camera)
        keyframe_camera.append(distinct.index(camera))
    return distinct, np.array(keyframe_camera, dtype=np.int32)


def build_map(
    keyframes: list[Keyframe],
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
    """Triangulate a map from ``[Keyframe]`` (:class:`hierloc.map.Keyframe`) -> (Map, stats).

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
    keyframes = keyframe_list(keyframes, "build_map")
    if not keyframes:
        raise ValueError("build_map: no images")
    features_config = replace(profile, build=config).map_features()  # build.resize_max, build.contrast_threshold
    extractor = make_extractor(features_config, profile.retrieval)
    # FREAK (the Direct+FREAK baseline) describes SIFT keypoints; an XFeat map has none
    with_freak = config.freak and features_config.kind == "sift"
    scales = [float(v) for v in config.descriptor_scales]
    if scales and features_config.kind != "xfeat":
        raise ValueError("build.descriptor_scales applies to XFeat maps only (SIFT is scale-invariant already)")
    model_info = _retrieval_model_info(profile) if retrieval else None
    stats: dict = {"keyframes": len(keyframes)}
    if ray_address and work_dir is None:
        logger.warning("--ray-address without --work: tasks on other machines cannot read this machine's temporary folder")
    own_executor = not isinstance(executor, Executor)
    runner = make_executor(executor, workers, ray_address, progress=progress) if own_executor else executor
    stats.update(runner.describe())
    try:
        # A temporary work folder only without --work: with one, nothing of the build lives
        # outside it (a second run, or every node of a Ray cluster, finds the same files).
        with _work_folder(work_dir) as work:
            graph = run_graph(
                keyframes, features_config, profile.retrieval, config, with_freak, scales, model_info is not None, runner, work, stats
            )
            t0 = time.perf_counter()
            built = call_task(
                "assembly",
                _assemble,
                (keyframes, graph, extractor, features_config, config, with_freak, scales, units, stats),
                os.environ.get(FAULT_ENV),
            )
    finally:
        if own_executor:
            runner.close()
    if model_info is not None:
        built = with_global_descriptor_arrays(built, graph.global_descriptors, model_info, profile.retrieval, graph.thumbnails)
    if config.match_words and built.num_points:
        t_words = time.perf_counter()
        words, points_word = build_match_words(built.points_descriptor, config.match_words)
        built = built.with_arrays(match_words=words, points_word=points_word)
        stats.update(match_words=len(words), match_words_s=round(time.perf_counter() - t_words, 3))
    stats["assembly_s"] = round(time.perf_counter() - t0, 3)
    stats.update(runner.report(), driver_peak_rss_mb=round(peak_rss_mb(), 1))
    return built, finish_stats(built, stats, started)


@contextlib.contextmanager
def _work_folder(work_dir):
    if work_dir is not None:
        yield Path(work_dir)
        return
    with tempfile.TemporaryDirectory(prefix="hierloc-build-") as temporary:
        yield Path(temporary)


def _retrieval_model_info(profile: Profile):
    """The retrieval model's info, or None (a warning) when there is no model: the map is still
    usable with prior ``all``."""
    try:
        return GlobalDescriptorModel(profile.retrieval).info
    except FileNotFoundError as error:
        logger.warning("no keyframe global descriptors (%s); the map is saved without them", error)
        return None


def _assemble(
    keyframes: list[Keyframe],
    graph,
    extractor,
    features_config,
    config: BuildConfig,
    with_freak: bool,
    scales: list,
    units: str,
    stats: dict,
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
    cameras, keyframe_camera = working_cameras(graph.cameras_working)
    built = Map.from_observations(
        keyframe_names=[kf.name for kf in keyframes],
        cameras=cameras,
        keyframe_camera=keyframe_camera,
        keyframe_world_from_camera=np.stack([kf.world_from_camera for kf in keyframes]),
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
    keyframes = [
        Keyframe(image.name, inside_folder(images_dir, image.name, "--images"), model.cameras[image.camera_id], image.world_from_camera)
        for _, image in sorted(model.images.items())
    ]
    return build_map(keyframes, profile, **kwargs)
