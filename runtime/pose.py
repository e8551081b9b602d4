"""Absolute pose from 2D-3D matches: PnP in RANSAC, refinement on the inliers, validity checks.

Pixels are hierloc (COLMAP) pixels and ``K`` is :attr:`Camera.K` of the same (working) image:
the two follow one convention, so OpenCV gets them as they are, with no 0.5 offset.
``solvePnPRansac`` returns ``camera_from_world``; it is inverted to ``world_from_camera`` here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import invert_pose, pose_matrix

SOLVERS = {"p3p": cv2.SOLVEPNP_P3P, "magsac": cv2.USAC_MAGSAC}


@dataclass
class PoseEstimate:
    success: bool
    camera_from_world: np.ndarray | None
    world_from_camera: np.ndarray | None
    num_inliers: int
    inliers: np.ndarray  # indices into the matches given
    reason: str = ""


def _failure(reason: str, num_inliers: int = 0) -> PoseEstimate:
    return PoseEstimate(False, None, None, num_inliers, np.zeros(0, dtype=np.int32), reason)


def estimate_pose(points_2d: np.ndarray, points_3d: np.ndarray, camera, config) -> PoseEstimate:
    """PnP-RANSAC with ``config.solver``; valid with >= ``min_inliers`` inliers in front of it."""
    points_2d = np.ascontiguousarray(points_2d, dtype=np.float64).reshape(-1, 2)
    points_3d = np.ascontiguousarray(points_3d, dtype=np.float64).reshape(-1, 3)
    if len(points_2d) != len(points_3d):
        raise ValueError(f"{len(points_2d)} 2D points but {len(points_3d)} 3D points")
    num = len(points_2d)
    if num < max(config.min_inliers, 4):
        return _failure(f"too few matches ({num} < {max(config.min_inliers, 4)})")
    K = camera.K
    distortion = camera.distortion
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points_3d,
            points_2d,
            K,
            distortion,
            iterationsCount=int(config.iterations),
            reprojectionError=float(config.reprojection_error_px),
            confidence=float(config.confidence),
            flags=SOLVERS[config.solver],
        )
    except cv2.error as error:  # degenerate samples (e.g. all points collinear)
        return _failure(f"solvePnPRansac failed: {str(error).strip().splitlines()[-1]}")
    if not ok or inliers is None or len(inliers) < config.min_inliers:
        return _failure(
            f"RANSAC found {0 if inliers is None else len(inliers)} inliers (< {config.min_inliers})",
            0 if inliers is None else len(inliers),
        )
    inliers = inliers.reshape(-1).astype(np.int32)
    if config.refine:
        rvec, tvec = cv2.solvePnPRefineLM(points_3d[inliers], points_2d[inliers], K, distortion, rvec, tvec)
        # Refinement can move the pose: recount inliers with the refined one.
        projected, _ = cv2.projectPoints(points_3d, rvec, tvec, K, distortion)
        errors = np.linalg.norm(projected.reshape(-1, 2) - points_2d, axis=1)
        refined = np.flatnonzero(errors < config.reprojection_error_px).astype(np.int32)
        if len(refined) >= len(inliers) * 0.9:
            inliers = refined
    R, _ = cv2.Rodrigues(rvec)
    camera_from_world = pose_matrix(R, tvec.reshape(3))
    # Points behind the camera can still reproject close to their keypoints; they are no support.
    depth = points_3d[inliers] @ R[2] + tvec.reshape(3)[2]
    inliers = inliers[depth > 0]
    if len(inliers) < config.min_inliers:
        return _failure(f"{len(inliers)} inliers in front of the camera (< {config.min_inliers})", len(inliers))
    if not np.isfinite(camera_from_world).all():
        return _failure("non-finite pose")
    return PoseEstimate(True, camera_from_world, invert_pose(camera_from_world), len(inliers), inliers)
