"""``hierloc map merge A B --images DIR --out C`` (issue 29): two maps that overlap become one, in A's frame.

1. B's keyframes (their images, ``--images``) are localized in A one by one
   (:func:`hierloc.build.update.localize_session`, no stream: a map's keyframes need not be a sequence);
   those with at least ``--min-inliers`` inliers pair B's camera centre with the one found in A.
2. A robust transform from B's frame to A's is fitted to those pairs
   (:func:`hierloc.build.sfm.align_similarity`: RANSAC on 3-point samples, Umeyama, inliers within
   ``--max-error`` A units, default 5 % of the centres' spread): a similarity, or a rigid transform when
   both maps are in metres (``--similarity`` fits the scale anyway). Its scale, inliers and residuals
   go to the output and to ``metadata.merges``. Fewer than ``--min-keyframes`` inlier keyframes: the
   overlap is too small to trust, and the merge is refused with the counts.
3. B's keyframes and points are carried into A's frame; a B point is the same as an A point when a
   B keyframe's observation of it was a PnP inlier of that A point (the keypoint at the same pixel:
   the same extractor on the same image), by majority over B's keyframes: its observations move to
   the A point and it is dropped. A's arrays come first, unchanged.
4. A B keyframe whose carried pose does not explain the A points it matched (:func:`carried_pose_stands`:
   an SfM map's drift, which no similarity fits) takes the pose the localizer found in A, and B's points
   are triangulated again from B's observations with the poses kept (:func:`retriangulate`).
"""

from __future__ import annotations

import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..geometry import Camera
from ..log import get_logger

logger = get_logger("merge")


def _localize_keyframes(a, b, images: Path, profile, progress: bool) -> list:
    """Every B keyframe whose image is in ``images``, localized in A, per B camera."""
    from ..images import read_image
    from .update import FrameOutcome, localize_session

    outcomes = []
    cameras = np.asarray(b.keyframe_camera)
    for camera_index in np.unique(cameras):
        keyframes = np.flatnonzero(cameras == camera_index)
        present = [int(k) for k in keyframes if (images / b.keyframe_names[k]).is_file()]
        for k in sorted(set(keyframes.tolist()) - set(present)):
            outcomes.append(FrameOutcome(int(k), b.keyframe_names[k], images / b.keyframe_names[k], 0.0, reason="no image"))
        if not present:
            continue
        working = b.cameras[int(camera_index)]
        first = read_image(images / b.keyframe_names[present[0]], profile.features.max_image_pixels)
        camera = working.scaled(first.shape[1] / working.width, first.shape[0] / working.height)
        frames = [(b.keyframe_names[k], images / b.keyframe_names[k]) for k in present]
        for k, outcome in zip(present, localize_session(a, profile, frames, camera, progress)):
            outcome.index = k
            outcomes.append(outcome)
    return sorted(outcomes, key=lambda o: o.index)


#: a carried pose stands where its median reprojection error on the A points its keyframe matched is
#: within this factor of the localized pose's own (and within ``build.max_reprojection_px``)
CARRIED_MAX_RATIO = 2.0


def carried_pose_stands(carried_px: float, localized_px: float, max_px: float) -> bool:
    """Whether a B keyframe keeps its pose carried by the fit (medians of the reprojection errors, in
    pixels, on the A points it matched, with the carried and with the localized pose). The bar alone
    (``max_px``) let 6 of kitti07's 40 --sfm keyframes keep carried poses 17-44 cm off: a camera moved
    along its optical axis moves distant points little (medians 1.98-2.00 px, against 0.34-0.64 px
    localized); with the ratio all 40 take the localized pose (1.1 cm median, 5.5 cm at most)."""
    return carried_px <= max_px and carried_px <= CARRIED_MAX_RATIO * localized_px


def fit_transform(source: np.ndarray, target: np.ndarray, rigid: bool, max_error: float | None) -> dict:
    """A from B: a robust similarity (:func:`hierloc.build.sfm.align_similarity`), refitted without scale
    on its inliers when ``rigid``."""
    from .sfm import align_similarity

    fit = align_similarity(source, target, max_error)
    if rigid:
        inliers = fit["inliers"]
        mu_s, mu_t = source[inliers].mean(axis=0), target[inliers].mean(axis=0)
        U, _, Vt = np.linalg.svd((target[inliers] - mu_t).T @ (source[inliers] - mu_s))
        S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
        R = U @ S @ Vt
        t = mu_t - R @ mu_s
        fit.update(scale=1.0, rotation=R, translation=t, residuals=np.linalg.norm(source @ R.T + t - target, axis=1))
    # agreement is within the threshold: where no sample agreed, align_similarity keeps every point (for
    # --align, whose residuals then say so), which a merge must not count as an overlap
    fit["inliers"] = fit["inliers"] & (fit["residuals"] <= fit["threshold"])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = fit["scale"] * fit["rotation"], fit["translation"]
    fit["a_from_b"] = T
    return fit


def _same_points(b, outcomes, inlier_keyframes) -> dict:
    """B point -> A point, by majority over the B keyframes whose observation was an inlier of it."""
    from .extend import _nearest_keypoints

    votes: dict[tuple[int, int], int] = {}
    for o in outcomes:
        if o.index not in inlier_keyframes or o.point_ids is None or o.working_camera is None:
            continue
        k = o.index
        start, end = int(b.keyframe_obs_indptr[k]), int(b.keyframe_obs_indptr[k + 1])
        camera = b.keyframe_camera_model(k)
        xy = np.asarray(o.points_2d, np.float64) * (camera.width / o.working_camera.width)
        found = _nearest_keypoints(np.asarray(b.keyframe_obs_xy[start:end], np.float64), xy, 0.5)
        for b_obs, a_point in zip(found[found >= 0], np.asarray(o.point_ids)[found >= 0]):
            key = (int(b.keyframe_obs_point[start + b_obs]), int(a_point))
            votes[key] = votes.get(key, 0) + 1
    best: dict[int, tuple[int, int]] = {}
    for (b_point, a_point), count in votes.items():
        if count > best.get(b_point, (-1, 0))[1]:
            best[b_point] = (a_point, count)
    return {b_point: a_point for b_point, (a_point, _) in best.items()}


def merge_maps(a, b, images, profile, min_keyframes: int = 5, min_inliers: int = 50, max_error=None, similarity=False, progress=True):
    """(merged Map, report): B localized in A, carried into A's frame, same points merged."""
    from .extend import _reprojection, refuse_unsupported

    started = time.perf_counter()
    for m in (a, b):
        refuse_unsupported(m, m.path)
    a_name, b_name = a.path or "map A", b.path or "map B"  # a map in memory (hierloc-bench grow --merge-sfm) has no folder
    if a.descriptor.kind != b.descriptor.kind or a.descriptor.dim != b.descriptor.dim:
        raise ValueError(f"map merge: {a_name} holds {a.descriptor.kind} descriptors, {b_name} {b.descriptor.kind}: one kind only")
    clash = sorted(set(a.keyframe_names) & set(b.keyframe_names))
    if clash:
        raise ValueError(f"map merge: keyframes {clash[:3]} are in both maps (merging a map with itself?)")
    profile = profile.replace(stream={"enabled": False})
    outcomes = _localize_keyframes(a, b, Path(images), profile, progress)
    good = [o for o in outcomes if o.success and o.inliers >= min_inliers]
    report = {"b_keyframes": b.num_keyframes, "localized": sum(o.success for o in outcomes), "confident": len(good)}
    report["not_localized"] = {o.name: o.reason for o in outcomes if not o.success}
    if len(good) < max(min_keyframes, 3):
        from .update import common_reasons

        missing = sum(o.reason == "no image" for o in outcomes)
        if missing == b.num_keyframes:
            raise ValueError(f"map merge: {images} holds none of the {b.num_keyframes} keyframe images of {b_name} (--images: B's images)")
        reasons = common_reasons(outcomes)
        raise ValueError(
            f"map merge: only {len(good)} of {b.num_keyframes} keyframes of {b_name} localized in {a_name} with >= {min_inliers} "
            f"inliers (--min-keyframes {min_keyframes}): the overlap is too small to trust"
            + (f"; not localized: {reasons}" if reasons else "")
        )
    source = np.stack([np.asarray(b.keyframe_world_from_camera[o.index])[:3, 3] for o in good])
    target = np.stack([o.world_from_camera[:3, 3] for o in good])
    rigid = a.units == "metres" and b.units == "metres" and not similarity
    fit = fit_transform(source, target, rigid, max_error)
    inliers = fit["inliers"]
    residuals = fit["residuals"]
    report["fit"] = {
        "kind": "rigid" if rigid else "similarity",
        "scale": float(fit["scale"]),
        "a_from_b": fit["a_from_b"].tolist(),
        "inliers": int(inliers.sum()),
        "threshold": float(fit["threshold"]),
        "median_residual": float(np.median(residuals[inliers])) if inliers.any() else None,
        "max_residual": float(residuals[inliers].max()) if inliers.any() else None,
        "outliers": [good[i].name for i in np.flatnonzero(~inliers)],
    }
    if inliers.sum() < max(min_keyframes, 3):
        from .sfm import umeyama

        scale, rotation, translation = umeyama(source, target)
        overall = float(np.median(np.linalg.norm(source @ rotation.T * scale + translation - target, axis=1)))
        raise ValueError(
            f"map merge: {int(inliers.sum())} of {len(good)} localized keyframes of {b_name} agree on one transform "
            f"within {fit['threshold']:.4g} {a.units} (--max-error; default 5 % of their centres' spread) "
            f"(--min-keyframes {min_keyframes}): the overlap is too small to trust; one similarity fitted to all of them "
            f"leaves a median residual of {overall:.4g} {a.units} (where their centres span less than the localizer's "
            f"error, a camera turning in place, a larger --max-error may fit)"
        )
    same = _same_points(b, outcomes, {good[i].index for i in np.flatnonzero(inliers)})
    # the same point in both frames: where the transform puts it near the A point (within the fit's threshold)
    T = fit["a_from_b"]
    same = {
        bp: ap
        for bp, ap in same.items()
        if np.linalg.norm(np.asarray(b.points_xyz[bp]) @ T[:3, :3].T + T[:3, 3] - np.asarray(a.points_xyz[ap])) <= fit["threshold"]
    }
    # the similarity carries B's own distortion along (an SfM map's drift: decimetres on kitti07): a B
    # keyframe localized in A (a fit inlier) whose carried pose does not explain the A points it matched
    # (:func:`carried_pose_stands`) takes its pose in A as the localizer refined it (it then has the
    # localizer's own error: templering up to 1.9 cm / 1.8 deg, where an exact B carried by the fit was
    # 5 mm off); B's points are then triangulated again from B's observations
    poses = _carry(T, b.keyframe_world_from_camera)
    reposed = []
    for i in np.flatnonzero(inliers):
        o = good[i]
        carried = _reprojection(o.points_3d, poses[o.index], o.working_camera, o.points_2d)
        localized = _reprojection(o.points_3d, o.world_from_camera, o.working_camera, o.points_2d)
        if not carried_pose_stands(float(np.median(carried)), float(np.median(localized)), profile.build.max_reprojection_px):
            # the localizer's pose as it is: Levenberg-Marquardt again on all its RANSAC inliers (within
            # pose.reprojection_error_px, 12 px) undid its annealed fit (kitti07 --sfm: 1.08 -> 1.52 cm median)
            poses[o.index] = np.asarray(o.world_from_camera, np.float64)
            reposed.append(o)
    # (refining the re-posed keyframes on B's points as well was measured worse: kitti07 --sfm merged
    # keyframes 1.45 -> 1.78 cm median, queries within 5 cm 97.5 -> 95 %: it pulls them toward the SfM's drift)
    points_b, obs_keep = retriangulate(b, poses, profile.build, profile.build.max_reprojection_px)
    reposed = [o.name for o in reposed]
    kept = np.isfinite(points_b[:, 0])
    report.update(keyframes_reposed=reposed, points_retriangulated=int(kept.sum()), points_dropped=int((~kept).sum()))
    same = {bp: ap for bp, ap in same.items() if kept[bp]}  # one that failed goes with its observations
    merged = _assemble(a, b, poses, same, points_b, obs_keep)
    report.update(
        points_merged=len(same), keyframes=merged.num_keyframes, points=merged.num_points, merge_s=round(time.perf_counter() - started, 3)
    )
    record = {"b": str(b.path), "when": datetime.now(timezone.utc).isoformat(timespec="seconds"), **report}
    merged.metadata["merges"] = list(a.metadata.get("merges") or []) + [record]
    return merged, report


def _carry(T: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """A similarity applied to poses: rotation stays a rotation, the centre scales."""
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / scale
    out = np.array(world_from_camera, dtype=np.float64, copy=True)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return out


def retriangulate(b, poses: np.ndarray, config, max_px: float) -> tuple[np.ndarray, np.ndarray]:
    """B's points from B's observations with B's keyframes at ``poses`` (A's frame): the point nearest
    its observations' rays (least squares), then again on the observations within ``max_px`` of it
    (in front of the camera). Returns the points (NaN: fewer than two
    such observations, or rays at less than ``build.min_triangulation_angle_deg``) and the mask of B's
    observations kept. Not the build's :func:`hierloc.build.triangulation.filter_and_triangulate`
    (DLT + Gauss-Newton): measured in its place, kitti07 alternate --merge-sfm (quiet, 2026-12-24)
    kept queries within 5 cm at 96.25 % against this one's 97.5 %."""
    import cv2

    obs_keyframe = b.observation_keyframes()
    obs_point = np.asarray(b.keyframe_obs_point, np.int64)
    xy = np.asarray(b.keyframe_obs_xy, np.float64)
    normalized = np.zeros_like(xy)
    focal = np.zeros(len(xy))
    keyframe_camera = np.asarray(b.keyframe_camera)
    for index, camera in enumerate(b.cameras):
        rows = np.flatnonzero(keyframe_camera[obs_keyframe] == index)
        if len(rows):
            normalized[rows] = cv2.undistortPoints(xy[rows].reshape(-1, 1, 2), camera.K, camera.distortion).reshape(-1, 2)
            focal[rows] = np.sqrt(camera.K[0, 0] * camera.K[1, 1])
    rotation, centre = poses[obs_keyframe, :3, :3], poses[obs_keyframe, :3, 3]
    rays = np.einsum("nij,nj->ni", rotation, np.concatenate([normalized, np.ones((len(xy), 1))], axis=1))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    keep = np.ones(len(xy), bool)
    points = np.full((b.num_points, 3), np.nan)
    for _ in range(2):
        projector = np.eye(3) - rays[:, :, None] * rays[:, None, :]  # the distance to a ray: |(I - d d^T)(X - c)|
        lhs, rhs = np.zeros((b.num_points, 3, 3)), np.zeros((b.num_points, 3))
        np.add.at(lhs, obs_point[keep], projector[keep])
        np.add.at(rhs, obs_point[keep], np.einsum("nij,nj->ni", projector[keep], centre[keep]))
        count = np.bincount(obs_point[keep], minlength=b.num_points)
        smallest = np.linalg.eigvalsh(lhs)[:, 0] / np.maximum(count, 1)
        # two rays at angle a: smallest eigenvalue (1 - cos a) / 2 (the widest pair dominates a longer track)
        wide = (count >= 2) & (smallest >= (1 - np.cos(np.radians(config.min_triangulation_angle_deg))) / 2 / np.maximum(count - 1, 1))
        points[:] = np.nan
        points[wide] = np.linalg.solve(lhs[wide], rhs[wide][:, :, None])[:, :, 0]
        local = np.einsum("nji,nj->ni", rotation, points[obs_point] - centre)  # camera_from_world: R^T (X - c)
        with np.errstate(invalid="ignore", divide="ignore"):
            error = focal * np.linalg.norm(local[:, :2] / local[:, 2:3] - normalized, axis=1)
            keep = np.isfinite(error) & (local[:, 2] > 0) & (error <= max_px)
    count = np.bincount(obs_point[keep], minlength=b.num_points)
    points[count < 2] = np.nan
    return points, keep & (count[obs_point] >= 2)


def _assemble(a, b, b_poses: np.ndarray, same: dict, points_b: np.ndarray, obs_keep: np.ndarray):
    """A's arrays, then B's: its keyframes at ``b_poses``, its points at ``points_b`` (NaN: dropped with
    their observations) but the ``same`` ones (B point -> A point), its observations in ``obs_keep``."""
    from ..localize.match_index import carried_vocabulary
    from ..map import Map

    keep = np.isfinite(points_b[:, 0])
    target = np.full(b.num_points, -1, np.int64)
    for b_point, a_point in same.items():
        keep[b_point], target[b_point] = False, a_point
    target[keep] = a.num_points + np.arange(int(keep.sum()))
    b_obs_keyframe = b.observation_keyframes() + a.num_keyframes
    b_obs_point = target[np.asarray(b.keyframe_obs_point)]
    # B's observations its check kept, of points kept or merged; one per (keyframe, point): two B points
    # merged into one A point seen by one keyframe
    valid = np.flatnonzero((b_obs_point >= 0) & np.asarray(obs_keep, bool))
    _, first = np.unique(b_obs_keyframe[valid] * (a.num_points + b.num_points + 1) + b_obs_point[valid], return_index=True)
    single = np.zeros(len(b_obs_point), bool)
    single[valid[first]] = True
    a_obs_keyframe = a.observation_keyframes()
    cameras: list[Camera] = list(a.cameras)
    b_camera = []
    for camera in b.cameras:
        if camera not in cameras:
            cameras.append(camera)
        b_camera.append(cameras.index(camera))
    optional = {}
    if a.has("pca_components") and b.has("keyframe_global_descriptors") and a.pca_mean.shape == b.pca_mean.shape:
        from ..localize.retrieval import project

        raw = np.asarray(b.keyframe_global_descriptors, np.float32)
        optional["keyframe_global_descriptors"] = np.concatenate([np.asarray(a.keyframe_global_descriptors), raw])
        optional["pca_mean"], optional["pca_components"] = np.asarray(a.pca_mean), np.asarray(a.pca_components)
        optional["keyframe_global_pca"] = np.concatenate([np.asarray(a.keyframe_global_pca), project(raw, a.pca_mean, a.pca_components)])
    elif a.has("pca_components"):
        logger.warning("map merge: %s has no keyframe global descriptors of A's model: the merged map has none", b.path)
    if optional and a.has("keyframe_thumbnail") and b.has("keyframe_thumbnail"):
        from ..localize.retrieval import thumbnail_arrays_with

        optional.update(thumbnail_arrays_with(a, b.keyframe_thumbnail))
    with_obs = a.has("keyframe_obs_descriptor") and b.has("keyframe_obs_descriptor")
    optional.update(carried_vocabulary(a, added_descriptors=np.asarray(b.points_descriptor)[keep]))  # B's points in A's words
    points_b = points_b[keep]
    metadata = dict(a.metadata)
    if not optional:
        metadata.pop("global_descriptor", None)
    if "keyframe_thumbnail" not in optional:
        metadata.pop("thumbnail_descriptor", None)
    return Map.from_observations(
        keyframe_names=list(a.keyframe_names) + list(b.keyframe_names),
        cameras=cameras,
        keyframe_camera=np.concatenate([np.asarray(a.keyframe_camera), np.asarray(b_camera, np.int32)[np.asarray(b.keyframe_camera)]]),
        keyframe_world_from_camera=np.concatenate([np.asarray(a.keyframe_world_from_camera), b_poses]),
        points_xyz=np.concatenate([np.asarray(a.points_xyz), points_b]),
        points_descriptor=np.concatenate([np.asarray(a.points_descriptor), np.asarray(b.points_descriptor)[keep]]),
        obs_keyframe=np.concatenate([a_obs_keyframe, b_obs_keyframe[single]]),
        obs_point=np.concatenate([np.asarray(a.keyframe_obs_point, np.int64), b_obs_point[single]]),
        obs_xy=np.concatenate([np.asarray(a.keyframe_obs_xy), np.asarray(b.keyframe_obs_xy)[single]]),
        units=a.units,
        metadata=metadata,
        obs_descriptor=np.concatenate([np.asarray(a.keyframe_obs_descriptor), np.asarray(b.keyframe_obs_descriptor)[single]])
        if with_obs
        else None,
        descriptor=a.descriptor,
        **optional,
    )


# --- the verb ------------------------------------------------------------------------------------
def add_merge_verb(map_verbs) -> None:
    p = map_verbs.add_parser("merge", help="two maps that overlap as one, in the first one's frame (B localized in A)")
    p.add_argument("a", help="the map whose frame the result keeps (only read)")
    p.add_argument("b", help="the map carried into A's frame (only read; may be in arbitrary units, e.g. --sfm)")
    p.add_argument("--images", required=True, help="B's keyframe images (the folder B was built from)")
    p.add_argument("--out", required=True, help="the merged map's directory")
    p.add_argument("--profile", default="default", help="profile name or YAML path")
    p.add_argument(
        "--prior", default=None, choices=["retrieval", "all"], help="the prior source for B's keyframes (default: the profile's)"
    )
    p.add_argument("--min-keyframes", type=int, default=5, help="fewer B keyframes agreeing on the transform: refused (default 5)")
    p.add_argument("--min-inliers", type=int, default=50, help="a B keyframe localized with fewer PnP inliers is not used (default 50)")
    p.add_argument("--max-error", type=float, default=None, help="inlier distance in A's units (default: 5 %% of the centres' spread)")
    p.add_argument("--similarity", action="store_true", help="fit the scale too when both maps are in metres (default: rigid)")
    p.set_defaults(func=cmd_map_merge)


def cmd_map_merge(args) -> int:
    import json

    from ..map import Map, check_can_save
    from ..stream.replay import replay_profile

    if args.min_keyframes < 3 or args.min_inliers < 4:
        raise ValueError("--min-keyframes must be at least 3 and --min-inliers at least 4")
    if args.max_error is not None and not args.max_error > 0:
        raise ValueError(f"--max-error must be > 0, got {args.max_error}")
    for given in (args.a, args.b):
        if Path(args.out).resolve() == Path(given).resolve():
            raise ValueError(f"map merge: --out {args.out} is an input map (the inputs are never changed: give a new folder)")
    if not Path(args.images).is_dir():
        raise ValueError(f"{args.images}: --images is not a folder")
    check_can_save(args.out)
    a, b = Map.load(args.a), Map.load(args.b)
    profile = replay_profile(args.profile, args.prior, None)
    merged, report = merge_maps(a, b, args.images, profile, args.min_keyframes, args.min_inliers, args.max_error, args.similarity)
    merged.save(args.out)
    print(f"map written to {args.out}")
    print(json.dumps({k: v for k, v in report.items() if k != "not_localized"} | {"not_localized": len(report["not_localized"])}))
    return 0
