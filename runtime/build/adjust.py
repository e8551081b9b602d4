"""A bundle adjustment of what ``hierloc map update --adjust`` added (issue 29), on pycolmap's Ceres
bundle adjuster (extra ``[sfm]``; not on the robot: an offline step).

Variable: the new keyframes' poses and the new points. Held constant: the old keyframes' poses, the old
points and every camera's intrinsics: they anchor the map's frame and scale, and the update keeps every
old array unchanged where nothing new was seen. Only the observations that involve something new
take part (a new keyframe's observations, old points included, and a new point's observations, old
keyframes included): an old keyframe's view of an old point has nothing left to change.

The loss is robust (``LOSS``, ``LOSS_SCALE_PX``): a link that the localizer's pose got wrong weighs
little. Afterwards the new observations are checked again as the triangulation checks them
(:func:`hierloc.build.triangulation.filter_and_triangulate`): in front of the camera and within
``build.max_reprojection_px``; a new point left with fewer than two observations, or whose widest pair
of rays is narrower than ``build.min_triangulation_angle_deg``, is dropped. What it did is returned as
a record (the session's manifest keeps it per round): iterations, initial and final cost, the
reprojection rms before and after (the same observations) and of those the checks kept, the pose
shifts, what the checks dropped.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ..geometry import invert_pose
from ..log import get_logger

logger = get_logger("update")

ADJUST_EXTRA = "map update --adjust needs pycolmap, the [sfm] extra: pip install 'hierloc[sfm]' (x86_64 only)"
# Cauchy: residuals well past the scale count almost nothing (COLMAP's mapper uses a soft loss at 1 px too)
LOSS = "CAUCHY"
LOSS_SCALE_PX = 1.0
MAX_ITERATIONS = 100


def import_pycolmap():
    """pycolmap, or a ValueError naming the extra (a one-line refusal, never a traceback)."""
    try:
        import pycolmap
    except ImportError:
        raise ValueError(ADJUST_EXTRA) from None
    return pycolmap


def _observations(map) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keyframe, point, xy) of every observation, keyframe-major as the map keeps them."""
    keyframe = map.observation_keyframes()
    return keyframe, np.asarray(map.keyframe_obs_point, np.int64), np.asarray(map.keyframe_obs_xy, np.float64)


def _errors(map, poses, obs_keyframe, obs_point, obs_xy, xyz) -> np.ndarray:
    """Reprojection error (px, inf behind the camera) of each observation with these poses and points."""
    from .extend import _reprojection

    error = np.empty(len(obs_point))
    for k in np.unique(obs_keyframe):
        rows = np.flatnonzero(obs_keyframe == k)
        error[rows] = _reprojection(xyz[obs_point[rows]], poses[k], map.keyframe_camera_model(int(k)), obs_xy[rows])
    return error


def _rms(error: np.ndarray) -> float | None:
    finite = error[np.isfinite(error)]
    return round(float(np.sqrt(np.mean(finite**2))), 4) if len(finite) else None


def _reconstruction(pycolmap, map, keyframes, points, obs_keyframe, obs_point, obs_xy):
    """(a pycolmap Reconstruction of these keyframes (image id = keyframe + 1, trivial rigs), points
    and observations, the cameras as the map has them (COLMAP models); map point -> point3D id)."""
    reconstruction = pycolmap.Reconstruction()
    used = sorted({int(map.keyframe_camera[k]) for k in keyframes})
    for c in used:
        camera = map.cameras[c]
        reconstruction.add_camera_with_trivial_rig(
            pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height, params=list(camera.params), camera_id=c + 1)
        )
    poses = np.asarray(map.keyframe_world_from_camera)
    slot = np.empty(len(obs_point), np.int64)  # each observation's point2D index in its image
    for k in keyframes:
        rows = np.flatnonzero(obs_keyframe == k)
        slot[rows] = np.arange(len(rows))
        image = pycolmap.Image(name=str(k), keypoints=obs_xy[rows], camera_id=int(map.keyframe_camera[k]) + 1, image_id=int(k) + 1)
        camera_from_world = invert_pose(poses[k])
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(camera_from_world[:3, :3]), camera_from_world[:3, 3])
        reconstruction.add_image_with_trivial_frame(image, pose)
    xyz = np.asarray(map.points_xyz)
    ids = {}  # map point -> pycolmap point3D id
    order = np.argsort(obs_point, kind="stable")
    starts = np.searchsorted(obs_point[order], points)
    ends = np.searchsorted(obs_point[order], points, side="right")
    for p, start, end in zip(points.tolist(), starts.tolist(), ends.tolist()):
        track = pycolmap.Track()
        for row in order[start:end].tolist():
            track.add_element(int(obs_keyframe[row]) + 1, int(slot[row]))
        ids[p] = reconstruction.add_point3D(xyz[p], track)
    return reconstruction, ids


def _problem_rows(involved, obs_keyframe, obs_point, first_keyframe: int, first_point: int, num_points: int) -> np.ndarray:
    """The observations the problem holds: those ``involved``, and for an old point that only one new
    keyframe sees, one of its old observations (pycolmap wants two per point; constant point, constant
    pose: it changes nothing). A new point with fewer than two observations stays out (and as it is)."""
    counts = np.bincount(obs_point[involved], minlength=num_points)
    old_point = np.arange(num_points) < first_point
    lonely = (counts == 1) & old_point
    candidates = np.flatnonzero(~involved & lonely[obs_point] & (obs_keyframe < first_keyframe))
    _, first = np.unique(obs_point[candidates], return_index=True)
    rows = involved.copy()
    rows[candidates[first]] = True
    enough = np.bincount(obs_point[rows], minlength=num_points) >= 2
    return rows & enough[obs_point]


def adjust_added(map, first_keyframe: int, first_point: int, build_config, threads: int = -1):
    """(map, record): ``map`` with its keyframes ``first_keyframe..`` and points ``first_point..``
    bundle adjusted against the rest held fixed, the new observations checked again. Nothing new: the
    same map, record ``{"adjusted": False, ...}``."""
    started = time.perf_counter()
    obs_keyframe, obs_point, obs_xy = _observations(map)
    involved = (obs_keyframe >= first_keyframe) | (obs_point >= first_point)
    record: dict = {"adjusted": False, "keyframes": map.num_keyframes - first_keyframe, "points": map.num_points - first_point}
    if first_keyframe >= map.num_keyframes or not involved.any():
        record["reason"] = "nothing added"
        return map, record
    pycolmap = import_pycolmap()
    pycolmap.logging.minloglevel = 0 if logger.isEnabledFor(logging.DEBUG) else 2
    xyz_before = np.asarray(map.points_xyz, np.float64)
    poses_before = np.asarray(map.keyframe_world_from_camera, np.float64)
    error_before = _errors(map, poses_before, obs_keyframe[involved], obs_point[involved], obs_xy[involved], xyz_before)
    rows = _problem_rows(involved, obs_keyframe, obs_point, first_keyframe, first_point, map.num_points)
    keyframe, point, xy = obs_keyframe[rows], obs_point[rows], obs_xy[rows]
    keyframes = np.unique(keyframe)
    points = np.unique(point)
    reconstruction, ids = _reconstruction(pycolmap, map, keyframes, points, keyframe, point, xy)
    config = pycolmap.BundleAdjustmentConfig()
    for k in keyframes.tolist():
        config.add_image(k + 1)
        if k < first_keyframe:
            config.set_constant_rig_from_world_pose(k + 1)  # frame id = image id (trivial frames)
    for c in {int(map.keyframe_camera[k]) for k in keyframes}:
        config.set_constant_cam_intrinsics(c + 1)
    for p in points[points < first_point].tolist():
        config.add_constant_point(ids[p])
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, LOSS)
    options.ceres.loss_function_scale = LOSS_SCALE_PX
    options.ceres.solver_options.max_num_iterations = MAX_ITERATIONS
    options.ceres.solver_options.num_threads = threads
    summary = pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()
    ceres = summary.ceres_summary
    record.update(
        observations=int(involved.sum()),
        anchor_observations=int((rows & ~involved).sum()),
        constant_keyframes=int((keyframes < first_keyframe).sum()),
        constant_points=int((points < first_point).sum()),
        loss=f"{LOSS.lower()} {LOSS_SCALE_PX} px",
        iterations=int(ceres.num_successful_steps + ceres.num_unsuccessful_steps),
        initial_cost=float(ceres.initial_cost),
        final_cost=float(ceres.final_cost),
        termination=str(summary.termination_type).rsplit(".", 1)[-1],
        rms_before_px=_rms(error_before),
    )
    if not summary.is_solution_usable():
        record.update(
            reason=f"the solver gave no usable solution ({record['termination']})", adjust_s=round(time.perf_counter() - started, 3)
        )
        logger.warning("bundle adjustment of the update: %s; the map is kept as it was", record["reason"])
        return map, record
    poses = poses_before.copy()
    for k in keyframes[keyframes >= first_keyframe].tolist():
        camera_from_world = np.eye(4)
        camera_from_world[:3, :] = reconstruction.image(k + 1).cam_from_world().matrix()
        poses[k] = invert_pose(camera_from_world)
    xyz = xyz_before.copy()
    for p in points[points >= first_point].tolist():  # a new point in the problem has two observations
        xyz[p] = reconstruction.point3D(ids[p]).xyz
    shifts = np.linalg.norm(poses[first_keyframe:, :3, 3] - poses_before[first_keyframe:, :3, 3], axis=1)
    record.update(pose_shift_median=float(np.median(shifts)), pose_shift_max=float(shifts.max()))
    # rms after: the same observations as before; rms kept: those the checks keep
    record["rms_after_px"] = _rms(_errors(map, poses, obs_keyframe[involved], obs_point[involved], obs_xy[involved], xyz))
    adjusted, dropped = _checked(map, poses, xyz, first_keyframe, first_point, build_config)
    record.update(dropped)
    final = _observations(adjusted)
    kept = (final[0] >= first_keyframe) | (final[1] >= first_point)
    geometry = np.asarray(adjusted.keyframe_world_from_camera), np.asarray(adjusted.points_xyz)
    record["rms_kept_px"] = _rms(_errors(adjusted, geometry[0], *(a[kept] for a in final), geometry[1]))
    record.update(adjusted=True, adjust_s=round(time.perf_counter() - started, 3))
    return adjusted, record


def _checked(map, poses, xyz, first_keyframe: int, first_point: int, build_config):
    """(the map with the adjusted poses and points, counts dropped): the new observations checked as
    the triangulation checks them (in front, within ``max_reprojection_px``), then the new points
    (two observations left, rays at least ``min_triangulation_angle_deg`` apart). Old rows are copied
    as they are."""
    from .prune import subset_map
    from .triangulation import max_triangulation_angle

    obs_keyframe, obs_point, obs_xy = _observations(map)
    new_obs = (obs_keyframe >= first_keyframe) | (obs_point >= first_point)
    error = np.zeros(len(obs_point))
    error[new_obs] = _errors(map, poses, obs_keyframe[new_obs], obs_point[new_obs], obs_xy[new_obs], xyz)
    keep_obs = ~new_obs | (error <= float(build_config.max_reprojection_px))
    keep_point = np.ones(map.num_points, bool)
    counts = np.bincount(obs_point[keep_obs], minlength=map.num_points)
    keep_point[first_point:] = counts[first_point:] >= 2
    centres = poses[:, :3, 3]
    mine = keep_obs & (obs_point >= first_point) & keep_point[obs_point]
    if mine.any():
        angles = max_triangulation_angle(xyz, obs_point[mine], obs_keyframe[mine], centres, map.num_points)
        keep_point[first_point:] &= angles[first_point:] >= float(build_config.min_triangulation_angle_deg)
    keep_obs &= keep_point[obs_point]
    dropped = {
        "observations_dropped": int((~keep_obs).sum()),
        "points_dropped": int((~keep_point).sum()),
    }
    adjusted = _with_geometry(map, poses, xyz)
    if dropped["observations_dropped"]:
        adjusted = subset_map(adjusted, np.ones(map.num_keyframes, bool), keep_point, keep_obs)
        if adjusted.cameras != map.cameras:  # subset_map drops cameras no keyframe uses: keep the map's list
            arrays = dict(adjusted.arrays, keyframe_camera=np.asarray(map.arrays["keyframe_camera"]))
            adjusted = _rebuilt(adjusted, map.cameras, arrays)
    return adjusted, dropped


def _with_geometry(map, poses, xyz):
    """The same map with these keyframe poses and point positions (every other array shared)."""
    arrays = dict(map.arrays)
    arrays["keyframe_world_from_camera"] = np.asarray(poses, np.float64)
    arrays["points_xyz"] = np.asarray(xyz, np.float64)
    return _rebuilt(map, map.cameras, arrays)


def _rebuilt(map, cameras, arrays):
    from ..map import Map

    return Map(list(map.keyframe_names), list(cameras), arrays, units=map.units, metadata=dict(map.metadata), descriptor=map.descriptor)


def adjust_session(grown, base, outcomes, build_config, stats: dict):
    """(map, record) after a round of ``map update --adjust rounds`` (or once, ``end``): every keyframe
    and point this session added so far (those past ``base``'s) adjusted against ``base``'s, so that
    the next round localizes against adjusted keyframes and the last round's adjustment is one over
    the whole session; the
    ``outcomes`` added (FrameOutcome, by name) take their keyframes' adjusted poses (the next round's
    motion checks use them); ``stats`` gains ``adjust_s``."""
    adjusted, record = adjust_added(grown, base.num_keyframes, base.num_points, build_config)
    index = {name: k for k, name in enumerate(adjusted.keyframe_names)}
    for o in outcomes:
        if o.name in index:
            o.world_from_camera = np.array(adjusted.keyframe_world_from_camera[index[o.name]])
    stats["adjust_s"] = round(stats.get("adjust_s", 0.0) + record.get("adjust_s", 0.0), 3)
    logger.info(
        "adjusted %d keyframes, %d points: rms %s -> %s px",
        record["keyframes"],
        record["points"],
        record.get("rms_before_px"),
        record.get("rms_after_px"),
    )
    return adjusted, record
