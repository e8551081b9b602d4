"""``hierloc map import-colmap``: a map from an existing COLMAP reconstruction.

Cameras, poses, 3D points and tracks come from the model; keypoints and descriptors from
``database.db``; each point's SIFT descriptor is the medoid of its observations' and its FREAK
descriptor is computed from the images (as :mod:`hierloc.build` does).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .build import json_stats, reprojection_errors, with_global_descriptors
from .config import Profile, load_profile
from .features import root_sift
from .formats.colmap import ColmapError, read_database, read_model
from .freak import FREAK_BYTES, best_freak_observation, compute_freak, create_freak
from .images import read_image
from .map import Map
from .triangulation import medoid_ranks


def import_colmap(
    sparse_dir,
    database,
    images_dir=None,
    profile: Profile | None = None,
    units: str = "unknown",
    retrieval: bool = True,
    freak: bool = True,
    database_descriptors: str = "sift",
) -> tuple[Map, dict]:
    """A map from a COLMAP reconstruction: its cameras, poses, 3D points and tracks; keypoints
    and descriptors from ``database.db``. Keypoints stay at the model's camera resolution.

    ``database_descriptors``: what the database holds, ``sift`` (hierloc's and OpenCV's SIFT) or
    ``rootsift`` (COLMAP's own extractor normalises with L1_ROOT by default, x512 in uint8: the
    quantisation of :func:`hierloc.features.root_sift`). SIFT is converted when the profile uses
    RootSIFT; RootSIFT for a SIFT profile is refused (it cannot be undone). Every observation's
    descriptor is kept (``keyframe_obs_descriptor``)."""
    if database_descriptors not in ("sift", "rootsift"):
        raise ValueError(f"import_colmap: database_descriptors must be sift or rootsift, got {database_descriptors!r}")
    started = time.perf_counter()
    profile = profile or load_profile("default")
    model = read_model(sparse_dir)
    _, db_images = read_database(database)
    image_ids = sorted(model.images)
    keyframe_of = {image_id: k for k, image_id in enumerate(image_ids)}
    camera_ids = sorted({model.images[i].camera_id for i in image_ids})
    cameras = [model.cameras[c] for c in camera_ids]
    db_rows = []
    for image_id in image_ids:
        image = model.images[image_id]
        if image.name not in db_images:
            raise ColmapError(f"{database}: image {image.name!r} of the model {sparse_dir} is not in the database")
        db_rows.append(db_images[image.name])

    obs_point, obs_keyframe, obs_keypoint = [], [], []
    point_ids = sorted(model.points3D)
    for p, point_id in enumerate(point_ids):
        point = model.points3D[point_id]
        for image_id, index in zip(point.image_ids, point.point2D_idxs):
            k = keyframe_of[int(image_id)]
            if not 0 <= index < len(db_rows[k].keypoints):
                raise ColmapError(
                    f"{database}: point {point_id} of {sparse_dir} observes keypoint {index} of "
                    f"{db_rows[k].name}, which has {len(db_rows[k].keypoints)} keypoints"
                )
            obs_point.append(p)
            obs_keyframe.append(k)
            obs_keypoint.append(int(index))
    obs_point = np.array(obs_point, dtype=np.int64)
    obs_keyframe = np.array(obs_keyframe, dtype=np.int64)
    obs_keypoint = np.array(obs_keypoint, dtype=np.int64)
    # Keypoints from the database; the model's POINTS2D are the same keypoints in the same
    # order when the model was made from this database, which is checked where it has them.
    obs_xy = np.array([db_rows[k].keypoints[i] for k, i in zip(obs_keyframe, obs_keypoint)]).reshape(-1, 2)
    by_keyframe = np.argsort(obs_keyframe, kind="stable")
    bounds = np.searchsorted(obs_keyframe[by_keyframe], np.arange(len(image_ids) + 1))
    observations_of = [by_keyframe[bounds[k] : bounds[k + 1]] for k in range(len(image_ids))]
    for k, image_id in enumerate(image_ids):
        model_xy = model.images[image_id].xys
        mine = observations_of[k]
        if len(model_xy) and len(mine):
            if len(model_xy) != len(db_rows[k].keypoints) or np.abs(model_xy[obs_keypoint[mine]] - obs_xy[mine]).max() > 1e-2:
                raise ColmapError(
                    f"{database}: the keypoints of {db_rows[k].name} differ from the POINTS2D of {sparse_dir} "
                    "(is this the database the model was reconstructed from?)"
                )
    obs_desc = np.array([db_rows[k].descriptors[i] for k, i in zip(obs_keyframe, obs_keypoint)], dtype=np.uint8).reshape(-1, 128)
    root = bool(profile.features.root_sift)
    if database_descriptors == "rootsift" and not root:
        raise ValueError(
            f"{database}: holds RootSIFT descriptors but the profile {profile.name!r} matches plain SIFT "
            "(features.root_sift: false); use a RootSIFT profile"
        )
    if root and database_descriptors == "sift":
        obs_desc = root_sift(obs_desc)
    num_points = len(point_ids)
    ranks = medoid_ranks(obs_point, obs_desc, num_points)
    medoid = np.zeros(num_points, dtype=np.int64)
    medoid[obs_point[ranks == 0]] = np.flatnonzero(ranks == 0)
    points_xyz = np.array([model.points3D[i].xyz for i in point_ids]).reshape(-1, 3)

    points_freak = None
    without_freak = 0
    if freak:
        if images_dir is None:
            raise ValueError("import_colmap: FREAK descriptors need the images (images_dir), or pass freak=False")
        freak_extractor = create_freak()
        obs_freak = np.zeros((len(obs_point), FREAK_BYTES), dtype=np.uint8)
        obs_valid = np.zeros(len(obs_point), dtype=bool)
        for k, row in enumerate(db_rows):
            mine = observations_of[k]
            if not len(mine):
                continue
            image = read_image(Path(images_dir) / row.name, profile.features.max_image_pixels)
            obs_freak[mine], obs_valid[mine] = compute_freak(freak_extractor, image, obs_xy[mine], row.sizes[obs_keypoint[mine]])
        first, has = best_freak_observation(obs_point, ranks, obs_valid)
        without_freak = int((~has).sum())
        survivors = np.flatnonzero(has)
        remap = -np.ones(num_points, dtype=np.int64)
        remap[survivors] = np.arange(len(survivors))
        obs_keep = has[obs_point]
        points_freak = obs_freak[first[has]]
        points_xyz = points_xyz[survivors]
        medoid = medoid[survivors]
        descriptors = obs_desc[medoid]
        obs_point, obs_keyframe, obs_xy = remap[obs_point[obs_keep]], obs_keyframe[obs_keep], obs_xy[obs_keep]
        obs_desc = obs_desc[obs_keep]
        num_points = len(survivors)
    else:
        descriptors = obs_desc[medoid]

    built = Map.from_observations(
        keyframe_names=[model.images[i].name for i in image_ids],
        cameras=cameras,
        keyframe_camera=np.array([camera_ids.index(model.images[i].camera_id) for i in image_ids], dtype=np.int32),
        keyframe_world_from_camera=np.stack([model.images[i].world_from_camera for i in image_ids]) if image_ids else np.zeros((0, 4, 4)),
        points_xyz=points_xyz,
        points_descriptor=descriptors.reshape(-1, 128),
        obs_keyframe=obs_keyframe,
        obs_point=obs_point,
        obs_xy=obs_xy,
        units=units,
        metadata={
            "source": {"colmap_model": str(sparse_dir), "database": str(database)},
            "local_descriptor": {"kind": "rootsift" if root else "sift"},
        },
        obs_descriptor=obs_desc,
        points_freak=points_freak,
    )
    if retrieval:
        if images_dir is None:
            raise ValueError("import_colmap: global descriptors need the images (images_dir), or pass retrieval=False")
        built = with_global_descriptors(built, [Path(images_dir) / name for name in built.keyframe_names], profile)
    errors = reprojection_errors(built)
    tracks = built.track_lengths()
    stats = {
        "keyframes": built.num_keyframes,
        "points": built.num_points,
        "observations": built.num_observations,
        "mean_track_length": float(tracks.mean()) if len(tracks) else 0.0,
        "median_reprojection_error_px": float(np.median(errors)) if len(errors) else float("nan"),
        "points_without_freak": without_freak,
        "build_time_s": round(time.perf_counter() - started, 3),
    }
    built.metadata["build"] = {"stats": json_stats(stats)}
    return built, stats
