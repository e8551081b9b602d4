"""Exact rendering of a synthetic scene: each plane warped by its plane-induced homography (OpenCV's
half-pixel shifts explicit), a per-pixel depth test, then the view's lighting."""

from __future__ import annotations

import cv2
import numpy as np

from ...geometry import Camera, invert_pose
from .scene import Lighting, Plane, Scene


# --- rendering --------------------------------------------------------------------------------
def _pixel_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates of the pixel centres: x (1xW) and y (Hx1); rays are (x, y, 1)."""
    K = camera.K
    u = np.arange(camera.width) + 0.5  # COLMAP: pixel index i has its centre at i + 0.5
    v = np.arange(camera.height) + 0.5
    # float32 is ample for the depth test and shading (the texture mapping itself is the
    # float64 homography given to warpPerspective) and halves the rendering time.
    x = ((u - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    y = ((v - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
    return x, y


# OpenCV pixel indices are COLMAP coordinates minus 0.5 (both in the image and in the texture).
_INDEX_FROM_PIXEL = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])


_PIXEL_FROM_INDEX = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])


def plane_homography(plane: Plane, camera: Camera, camera_from_world: np.ndarray) -> np.ndarray:
    """Image pixel (COLMAP) <- texture pixel (COLMAP) homography induced by the plane."""
    P = camera.K @ camera_from_world[:3, :]
    return P @ np.vstack([plane.texture_to_world(), [0.0, 0.0, 1.0]])


def render_view(
    scene: Scene,
    camera: Camera,
    camera_from_world: np.ndarray,
    lighting: Lighting | None = None,
    rays: tuple[np.ndarray, np.ndarray] | None = None,
):
    """Render one view: (image uint8 HxWx3, depth float32 HxW (inf where nothing), plane index
    int16 HxW (-1 where nothing)). ``lighting=None`` renders the bare textures."""
    rays = _pixel_rays(camera) if rays is None else rays
    height, width = camera.height, camera.width
    R, t = camera_from_world[:3, :3], camera_from_world[:3, 3]
    depth = np.full((height, width), np.inf, np.float32)
    plane_index = np.full((height, width), -1, np.int16)
    x, y = rays
    for index, plane in enumerate(scene.planes):
        # A plane wholly behind the camera covers no pixel (its points' depths are convex
        # combinations of its corners'): skipping it changes no pixel and halves the work in a corridor.
        corners = plane.world_point(
            np.array([0.0, 1.0, 0.0, 1.0]) * plane.texture_size[0], np.array([0.0, 0.0, 1.0, 1.0]) * plane.texture_size[1]
        )
        if np.max(corners @ R[2] + t[2]) < -1e-3:
            continue
        origin = R @ plane.origin + t
        normal = (R @ plane.normal).astype(np.float32)
        u_axis, v_axis = (R @ plane.u_axis).astype(np.float32), (R @ plane.v_axis).astype(np.float32)
        origin = origin.astype(np.float32)
        # Everything below is linear in the ray (x, y, 1), so it is built from a row and a column.
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (normal @ origin) / (normal[0] * x + normal[1] * y + normal[2])  # depth along the optical axis
            a = z * (u_axis[0] * x + u_axis[1] * y + u_axis[2]) - u_axis @ origin
            b = z * (v_axis[0] * x + v_axis[1] * y + v_axis[2]) - v_axis @ origin
        inside = (z > 1e-6) & (a >= 0) & (a <= plane.u_length) & (b >= 0) & (b <= plane.v_length)
        nearer = inside & (z < depth)  # per-pixel depth test: the nearest plane wins
        depth[nearer] = z[nearer]
        plane_index[nearer] = index
    image = np.zeros((height, width, 3), np.uint8)
    for index, plane in enumerate(scene.planes):
        mask = plane_index == index
        if not mask.any():
            continue
        H = plane_homography(plane, camera, camera_from_world)
        texture_index_from_image_index = _INDEX_FROM_PIXEL @ np.linalg.inv(H) @ _PIXEL_FROM_INDEX
        warped = cv2.warpPerspective(
            plane.texture,
            texture_index_from_image_index,
            (width, height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        cv2.copyTo(warped, mask.view(np.uint8), image)
    if lighting is not None:
        image = _apply_lighting(image, depth, rays, camera_from_world, lighting)
    return image, depth, plane_index


def _apply_lighting(image, depth, rays, camera_from_world, lighting: Lighting) -> np.ndarray:
    height, width = depth.shape
    shade = np.ones((height, width), np.float32)
    if lighting.shadows:
        world_from_camera = invert_pose(camera_from_world)
        finite = np.where(np.isfinite(depth), depth, 0.0)
        x, y = rays
        for normal, offset, softness, strength in lighting.shadows:
            # n . X_world = n . (R_wc (z * ray) + C), linear in the ray again.
            n_camera = world_from_camera[:3, :3].T @ np.asarray(normal, float)
            along = finite * (n_camera[0] * x + n_camera[1] * y + n_camera[2])
            signed = (along + np.asarray(normal, float) @ world_from_camera[:3, 3] - offset) / softness
            shade *= (1.0 - strength / (1.0 + np.exp(-np.clip(signed, -50, 50)))).astype(np.float32)
    angle, amplitude = lighting.gradient
    if amplitude:
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        ramp = ((xx / width - 0.5) * np.cos(angle) + (yy / height - 0.5) * np.sin(angle)).astype(np.float32)
        shade *= 1.0 + amplitude * ramp
    value = image.astype(np.float32) / 255.0 * shade[..., None] * np.asarray(lighting.gain, np.float32)
    value = np.clip(value, 0.0, 1.0) ** np.float32(lighting.gamma) * 255.0
    if lighting.noise_sigma:
        rng = np.random.default_rng(lighting.noise_seed)
        value += rng.standard_normal(value.shape, dtype=np.float32) * np.float32(lighting.noise_sigma)
    return np.clip(np.rint(value), 0, 255).astype(np.uint8)
