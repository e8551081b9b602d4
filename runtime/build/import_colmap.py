"""``hierloc map import-colmap``: a map from an existing COLMAP reconstruction.

Cameras, poses, 3D points and tracks come from the model; keypoints and descriptors from
``database.db``; each point's SIFT descriptor is the medoid of its observations' and its FREAK
descriptor is computed from the images (as :mod:`hierloc.build.builder` does).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .builder import _retrieval_model_info, finish_stats, map_stats, renumber_points
from .builder import points_freak as shared_points_freak
from ..config import Profile, load_profile
from .executors import Task, make_executor
from ..features import root_sift
from ..formats.colmap import ColmapError, read_database, read_model
from ..features.freak import FREAK_BYTES, compute_freak, create_freak
from ..images import read_image
from ..map import Map
from ..localize.retrieval import with_global_descriptor_arrays
from .triangulation import medoid_ranks


def import_colmap(
    sparse_dir,
    database,
    images_dir=None,
    profile: Profile | None = None,
    units: str = "unknown",
    retrieval: bool = True,
    freak: bool | None = None,
    database_descriptors: str = "sift",
    features: dict | None = None,
    local_descriptor: dict | None = None,
    workers: int | None = 1,
    executor: str = "local",
    ray_address: str | None = None,
) -> tuple[Map, dict]:
    """A map from a COLMAP reconstruction: its cameras, poses, 3D points and tracks; keypoints
    and descriptors from ``database.db``. Keypoints stay at the model's camera resolution.

    ``database_descriptors``: what the database holds, ``sift`` (hierloc's and OpenCV's SIFT) or
    ``rootsift`` (COLMAP's own extractor normalises with L1_ROOT by default, x512 in uint8: the
    quantisation of :func:`hierloc.features.root_sift`). SIFT is converted when the profile uses
    RootSIFT; RootSIFT for a SIFT profile is refused (it cannot be undone). Every observation's
    descriptor is kept (``keyframe_obs_descriptor``). The per-image work (FREAK, global descriptors)
    runs as tasks on ``executor`` with ``workers`` (:mod:`hierloc.build.executors`, as ``build_map``).

    ``features`` (name -> :class:`~hierloc.formats.colmap.DatabaseImage`) replaces what ``database``
    holds: the keypoints the model was reconstructed from with descriptors already in the profile's
    kind (:mod:`hierloc.build.sfm` passes its own, XFeat's float descriptors included, which COLMAP's
    database cannot hold), and ``local_descriptor`` the map's record of them."""
    if database_descriptors not in ("sift", "rootsift"):
        raise ValueError(f"import_colmap: database_descriptors must be sift or rootsift, got {database_descriptors!r}")
    profile = profile or load_profile("default")
    if freak is None:  # the profile's build.freak: off for production maps (issue 17)
        freak = bool(profile.build.freak) and profile.features.kind == "sift"
    if freak and images_dir is None:
        raise ValueError("import_colmap: FREAK descriptors need the images (images_dir), or pass freak=False")
    if retrieval and images_dir is None:
        raise ValueError("import_colmap: global descriptors need the images (images_dir), or pass retrieval=False")
    started = time.perf_counter()
    model = read_model(sparse_dir)
    from ..formats.inputs import inside_folder

    for image in model.images.values() if images_dir is not None else ():  # names stay inside --images (issue 23)
        inside_folder(Path(images_dir), image.name, "--images")
    db_images = features if features is not None else read_database(database)[1]
    image_ids = sorted(model.images)
    db_rows = _database_rows(model, image_ids, db_images, database, sparse_dir)
    obs = _model_observations(model, image_ids, db_rows, database, sparse_dir)
    root = bool(profile.features.root_sift)
    if features is not None:  # already the profile's kind (SIFT, RootSIFT or XFeat)
        dim = db_rows[0].descriptors.shape[1] if db_rows else 128
        obs_desc = np.array([db_rows[k].descriptors[i] for k, i in zip(obs.keyframe, obs.keypoint)]).reshape(-1, dim)
    else:
        obs_desc = _observation_descriptors(obs, db_rows, root, database_descriptors, database, profile.name)
    point_ids = sorted(model.points3D)
    points_xyz = np.array([model.points3D[i].xyz for i in point_ids]).reshape(-1, 3)
    ranks = medoid_ranks(obs.point, obs_desc, len(point_ids))
    points_freak = None
    without_freak = 0
    model_info = _retrieval_model_info(profile) if retrieval else None
    per_image = _per_image(obs, db_rows, images_dir, profile, freak, model_info is not None, make_executor(executor, workers, ray_address))
    if freak:
        obs_freak, obs_valid = _observation_freak(obs, db_rows, per_image)
        points_freak, has, obs_keep = shared_points_freak(obs.point, ranks, obs_valid, obs_freak)
        without_freak = int((~has).sum())
        _, obs.point = renumber_points(has, obs.point)
        obs.keyframe, obs.xy, obs_desc, ranks = obs.keyframe[obs_keep], obs.xy[obs_keep], obs_desc[obs_keep], ranks[obs_keep]
        points_xyz = points_xyz[has]
    medoid = np.zeros(len(points_xyz), dtype=np.int64)
    medoid[obs.point[ranks == 0]] = np.flatnonzero(ranks == 0)
    camera_ids = sorted({model.images[i].camera_id for i in image_ids})
    built = Map.from_observations(
        keyframe_names=[model.images[i].name for i in image_ids],
        cameras=[model.cameras[c] for c in camera_ids],
        keyframe_camera=np.array([camera_ids.index(model.images[i].camera_id) for i in image_ids], dtype=np.int32),
        keyframe_world_from_camera=np.stack([model.images[i].world_from_camera for i in image_ids]) if image_ids else np.zeros((0, 4, 4)),
        points_xyz=points_xyz,
        points_descriptor=obs_desc[medoid].reshape(-1, obs_desc.shape[1]),
        obs_keyframe=obs.keyframe,
        obs_point=obs.point,
        obs_xy=obs.xy,
        units=units,
        metadata={
            "source": {"colmap_model": str(sparse_dir), "database": str(database)},
            "local_descriptor": local_descriptor or {"kind": "rootsift" if root else "sift"},
        },
        obs_descriptor=obs_desc,
        points_freak=points_freak,
    )
    if model_info is not None:
        descriptors = np.stack([result["global_descriptor"] for result in per_image]).astype(np.float32)
        built = with_global_descriptor_arrays(built, descriptors, model_info, profile.retrieval)
    stats = {"keyframes": built.num_keyframes, **map_stats(built), "points_without_freak": without_freak}
    return built, finish_stats(built, stats, started)


def _database_rows(model, image_ids, db_images, database, sparse_dir) -> list:
    """The database row of each model image, in ``image_ids`` order."""
    rows = []
    for image_id in image_ids:
        image = model.images[image_id]
        if image.name not in db_images:
            raise ColmapError(f"{database}: image {image.name!r} of the model {sparse_dir} is not in the database")
        rows.append(db_images[image.name])
    return rows


@dataclass
class _ModelObservations:
    point: np.ndarray  # index into the model's sorted point ids
    keyframe: np.ndarray  # index into the model's sorted image ids
    keypoint: np.ndarray  # index into the database row's keypoints
    xy: np.ndarray  # the database keypoints
    of_keyframe: list  # per keyframe, the indices of its observations


def _model_observations(model, image_ids, db_rows, database, sparse_dir) -> _ModelObservations:
    """Every (point, image, keypoint) of the model's tracks, with the database's keypoints; checks
    that the model's POINTS2D are those keypoints, where the model has them."""
    keyframe_of = {image_id: k for k, image_id in enumerate(image_ids)}
    obs_point, obs_keyframe, obs_keypoint = [], [], []
    for p, point_id in enumerate(sorted(model.points3D)):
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
    obs_keyframe = np.array(obs_keyframe, dtype=np.int64)
    obs_keypoint = np.array(obs_keypoint, dtype=np.int64)
    obs_xy = np.array([db_rows[k].keypoints[i] for k, i in zip(obs_keyframe, obs_keypoint)]).reshape(-1, 2)
    by_keyframe = np.argsort(obs_keyframe, kind="stable")
    bounds = np.searchsorted(obs_keyframe[by_keyframe], np.arange(len(image_ids) + 1))
    of_keyframe = [by_keyframe[bounds[k] : bounds[k + 1]] for k in range(len(image_ids))]
    # The model's POINTS2D are the database's keypoints in the same order when the model was
    # made from this database.
    for k, image_id in enumerate(image_ids):
        model_xy = model.images[image_id].xys
        mine = of_keyframe[k]
        if len(model_xy) and len(mine):
            if len(model_xy) != len(db_rows[k].keypoints) or np.abs(model_xy[obs_keypoint[mine]] - obs_xy[mine]).max() > 1e-2:
                raise ColmapError(
                    f"{database}: the keypoints of {db_rows[k].name} differ from the POINTS2D of {sparse_dir} "
                    "(is this the database the model was reconstructed from?)"
                )
    return _ModelObservations(np.array(obs_point, dtype=np.int64), obs_keyframe, obs_keypoint, obs_xy, of_keyframe)


def _observation_descriptors(obs: _ModelObservations, db_rows, root: bool, database_descriptors: str, database, profile_name) -> np.ndarray:
    """Each observation's database descriptor, in the profile's kind (SIFT -> RootSIFT if asked)."""
    rows = [db_rows[k].descriptors[i] for k, i in zip(obs.keyframe, obs.keypoint)]
    obs_desc = np.array(rows, dtype=np.uint8).reshape(-1, 128)
    if database_descriptors == "rootsift" and not root:
        raise ValueError(
            f"{database}: holds RootSIFT descriptors but the profile {profile_name!r} matches plain SIFT "
            "(features.root_sift: false); use a RootSIFT profile"
        )
    return root_sift(obs_desc) if root and database_descriptors == "sift" else obs_desc


def _observation_freak(obs: _ModelObservations, db_rows, per_image: list) -> tuple[np.ndarray, np.ndarray]:
    """FREAK at every observation's keypoint, computed on its image: (descriptors, valid)."""
    obs_freak = np.zeros((len(obs.point), FREAK_BYTES), dtype=np.uint8)
    obs_valid = np.zeros(len(obs.point), dtype=bool)
    for k in range(len(db_rows)):
        mine = obs.of_keyframe[k]
        if len(mine):
            obs_freak[mine], obs_valid[mine] = per_image[k]["freak"], per_image[k]["freak_valid"]
    return obs_freak, obs_valid


def _per_image(obs: _ModelObservations, db_rows, images_dir, profile: Profile, freak: bool, retrieval: bool, executor) -> list:
    """Per keyframe, the work on its image as a task (:mod:`hierloc.build.executors`): FREAK at its
    observations' keypoints, its global descriptor."""
    if not (freak or retrieval):
        return [{} for _ in db_rows]
    accelerator = replace(profile.retrieval, threads=1) if retrieval else None
    tasks = []
    for k, row in enumerate(db_rows):
        mine = obs.of_keyframe[k]
        xy, sizes = (obs.xy[mine], row.sizes[obs.keypoint[mine]]) if freak and len(mine) else (None, None)
        path = str(Path(images_dir) / row.name)
        tasks.append(Task(f"image:{row.name}", colmap_image_task, (path, xy, sizes, profile.features.max_image_pixels, accelerator)))
    with executor:
        return executor.run("images", tasks)


def colmap_image_task(path: str, xy, sizes, max_image_pixels: int, accelerator) -> dict:
    """One keyframe's image: FREAK at ``xy`` (None: none), the global descriptor (``accelerator``:
    the retrieval settings; None: none)."""
    from .graph import _cached

    out = {}
    if xy is not None:
        image = read_image(Path(path), max_image_pixels)
        out["freak"], out["freak_valid"] = compute_freak(_cached("freak", None, create_freak), image, xy, sizes)
    if accelerator is not None:
        from ..localize.retrieval import GlobalDescriptorModel

        model = _cached("retrieval", accelerator, lambda: GlobalDescriptorModel(accelerator))
        out["global_descriptor"] = np.array(model(read_image(Path(path))), dtype=np.float32)
    return out
