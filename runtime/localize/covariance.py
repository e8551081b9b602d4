"""The 6x6 covariance of a PnP pose, from its inliers (first-order propagation).

At the solution, the reprojection residuals ``r = pi(K (R_cw (X - c))) - u`` are linearised in a
perturbation of ``world_from_camera``: ``c = c_hat + d_c`` (the camera centre in the world) and
``R_wc = exp([d_theta]x) R_hat_wc`` (a rotation about the *world* axes). With ``J`` (2n x 6) the
Jacobian of the residuals in ``(d_c, d_theta)`` and ``sigma^2 = |r|^2 / (2n - 6)`` the residual
variance per coordinate, the covariance is ``sigma^2 (J^T J)^-1``.

The order ``(x, y, z, rotation about X, rotation about Y, rotation about Z)`` and the world-fixed
axes are those of ROS ``geometry_msgs/PoseWithCovariance`` in the ``map`` frame, so the matrix
goes into the message as it is. Units: map units and radians. Pixels are pinhole pixels: with a
distorted camera, undistort the 2D points first (:func:`hierloc.geometry.undistort_points`).
"""

from __future__ import annotations

import numpy as np


def skew_batch(v: np.ndarray) -> np.ndarray:
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def reprojection_jacobian(world_from_camera: np.ndarray, K: np.ndarray, points_3d: np.ndarray) -> np.ndarray:
    """(2n, 6) d(pixel) / d(d_c, d_theta) at the pose, rows (u_0, v_0, u_1, v_1, ...)."""
    R_wc = world_from_camera[:3, :3]
    centre = world_from_camera[:3, 3]
    R_cw = R_wc.T
    offsets = np.asarray(points_3d, dtype=np.float64).reshape(-1, 3) - centre  # X - c, world frame
    p = offsets @ R_cw.T  # points in the camera
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    n = len(p)
    d_pixel_d_p = np.zeros((n, 2, 3))
    d_pixel_d_p[:, 0, 0] = fx / z
    d_pixel_d_p[:, 0, 2] = -fx * x / z**2
    d_pixel_d_p[:, 1, 1] = fy / z
    d_pixel_d_p[:, 1, 2] = -fy * y / z**2
    # p = R_cw exp(-[d_theta]x) (X - c - d_c): dp/dd_c = -R_cw, dp/dd_theta = R_cw [X - c]x
    d_p = np.zeros((n, 3, 6))
    d_p[:, :, :3] = -R_cw
    d_p[:, :, 3:] = np.einsum("ij,njk->nik", R_cw, skew_batch(offsets))
    return np.einsum("nij,njk->nik", d_pixel_d_p, d_p).reshape(2 * n, 6)


def pose_covariance(world_from_camera: np.ndarray, K: np.ndarray, points_2d: np.ndarray, points_3d: np.ndarray) -> np.ndarray | None:
    """6x6 covariance of ``world_from_camera`` from its inlier matches, or None when it is not
    determined (fewer than 4 inliers, points behind the camera, a degenerate geometry)."""
    points_2d = np.asarray(points_2d, dtype=np.float64).reshape(-1, 2)
    points_3d = np.asarray(points_3d, dtype=np.float64).reshape(-1, 3)
    n = len(points_2d)
    if n < 4 or len(points_3d) != n:
        return None
    camera_from_world = np.linalg.inv(world_from_camera)
    p = points_3d @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    if not (p[:, 2] > 1e-12).all():
        return None
    projected = (p[:, :2] / p[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    residuals = projected - points_2d
    sigma2 = float((residuals**2).sum()) / (2 * n - 6)
    J = reprojection_jacobian(world_from_camera, K, points_3d)
    information = J.T @ J
    if not np.isfinite(information).all() or np.linalg.cond(information) > 1e12:
        return None
    covariance = sigma2 * np.linalg.inv(information)
    return 0.5 * (covariance + covariance.T)
