"""Which keyframes are matched with which, and how a pair is matched and verified: the pieces of
map building (:mod:`hierloc.build.builder`) that each task of the build graph (:mod:`hierloc.build.graph`)
runs, kept apart from both so that neither imports the other.

* pairs from known poses: the nearest keyframes by position and view direction
  (:func:`select_pairs`, in blocks: linear in the keyframes), and partners chosen for
  triangulation angle (:func:`wide_partners`);
* a pair's matches: mutual nearest neighbours with Lowe's ratio test (:func:`match_ratio_mutual`),
  verified against the known epipolar geometry (:func:`fundamental_from_poses`,
  :func:`sampson_distance`) on undistorted keypoints (:func:`undistort_keypoints`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Camera, invert_pose, undistort_points


def undistort_keypoints(xy: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels of ``camera`` -> the pixels its pinhole part (``camera.K``) would see
    (:func:`hierloc.geometry.undistort_points`). The geometry of map building (epipolar checks,
    triangulation) runs on these; the map stores the measured keypoints with the distorted camera."""
    return undistort_points(xy, camera.K, camera.distortion)


def select_pairs(world_from_camera: np.ndarray, num_pairs: int, max_view_angle_deg: float, block: int = 256) -> np.ndarray:
    """Unique pairs (i < j): each keyframe's ``num_pairs`` nearest centres with overlapping views."""
    centres = world_from_camera[:, :3, 3]
    directions = world_from_camera[:, :3, 2]
    num = len(centres)
    if num < 2:
        return np.zeros((0, 2), dtype=np.int64)
    min_cos = np.cos(np.radians(max_view_angle_deg))
    # Cameras at the same centre (a rotating rig) have no baseline to triangulate with.
    extent = max(float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0))), 1e-12)
    k = min(num_pairs, num - 1)
    chosen = []
    for start in range(0, num, block):  # a block of rows at a time: memory stays O(block x K)
        rows = np.arange(start, min(num, start + block))
        distance = np.linalg.norm(centres[None, :, :] - centres[rows, None, :], axis=2)
        allowed = (directions[rows] @ directions.T >= min_cos) & (distance > 1e-9 * extent)
        allowed[np.arange(len(rows)), rows] = False
        masked = np.where(allowed, distance, np.inf)
        for r, i in enumerate(rows):
            count = min(k, int(allowed[r].sum()))
            if count == 0:
                continue
            # the count-th smallest distance, then every candidate up to it (ties too) sorted
            # stably: the first k of a stable argsort of all candidates, in O(K) instead of O(K log K)
            kth = np.partition(masked[r], count - 1)[count - 1]
            near = np.flatnonzero(masked[r] <= kth)
            nearest = near[np.argsort(masked[r][near], kind="stable")[:count]]
            chosen.append(np.stack([np.minimum(i, nearest), np.maximum(i, nearest)], axis=1))
    if not chosen:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(np.concatenate(chosen), axis=0).astype(np.int64).reshape(-1, 2)


def view_overlap(world_from_camera: np.ndarray, cameras: list, i: int, grid: int = 5) -> np.ndarray:
    """Per keyframe j, the fraction of keyframe i's field of view that j sees, for points far
    away (rays rotated into j, translation ignored): a scale-free overlap from poses alone."""
    K = np.stack([c.K for c in cameras])
    size = np.array([[c.width, c.height] for c in cameras], dtype=np.float64)
    return view_overlap_arrays(world_from_camera, K, size, i, grid)


def view_overlap_arrays(world_from_camera: np.ndarray, K: np.ndarray, size: np.ndarray, i: int, grid: int = 5, js=None) -> np.ndarray:
    """:func:`view_overlap` with the cameras as arrays: ``K`` (Kx3x3), ``size`` (Kx2: width, height);
    ``js``: only for these keyframes (the same numbers, in their order)."""
    js = slice(None) if js is None else np.asarray(js)
    u = (np.arange(grid) + 0.5) / grid * size[i, 0]
    v = (np.arange(grid) + 0.5) / grid * size[i, 1]
    pixels = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
    rays = np.column_stack([pixels, np.ones(len(pixels))]) @ np.linalg.inv(K[i]).T
    world_rays = rays @ world_from_camera[i, :3, :3].T
    in_j = np.einsum("jab,rb->jra", np.transpose(world_from_camera[js, :3, :3], (0, 2, 1)), world_rays)  # j x rays x 3
    uvw = np.einsum("jab,jrb->jra", K[js], in_j)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :, :2] / uvw[:, :, 2:3]
    inside = (in_j[:, :, 2] > 0) & (uv >= 0).all(axis=2) & (uv <= size[js][:, None, :]).all(axis=2)
    return inside.mean(axis=1)


def keyframe_depths(matches: list, keyframes: list, camera_from_world: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Per keyframe, the scene depth seen by its verified matches: 1 / the median inverse depth of
    their two-view midpoints (inverse depth: its noise is symmetric at small baselines, where a
    depth's is not); NaN for a keyframe without matches."""
    inverse = [[] for _ in keyframes]
    for i, j, m, _ in matches:
        rays = []
        for k, column in ((i, 0), (j, 1)):
            xy = undistort_keypoints(keyframes[k].keypoints[m[:, column]], keyframes[k].camera)
            local = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(keyframes[k].camera.K).T
            rays.append(local @ camera_from_world[k, :3, :3])  # world directions, camera z = 1
        a, b = rays
        baseline = centres[j] - centres[i]
        # closest points of the rays c_i + s a and c_j + t b: s is the depth along i's axis (a_z = 1)
        aa, bb, ab = (a * a).sum(1), (b * b).sum(1), (a * b).sum(1)
        ad, bd = a @ baseline, b @ baseline
        denominator = aa * bb - ab * ab
        s_inverse = denominator / np.where(np.abs(ad * bb - ab * bd) > 1e-300, ad * bb - ab * bd, np.nan)
        t_inverse = denominator / np.where(np.abs(ab * ad - aa * bd) > 1e-300, ab * ad - aa * bd, np.nan)
        inverse[i].append(s_inverse[np.isfinite(s_inverse)])
        inverse[j].append(t_inverse[np.isfinite(t_inverse)])
    return median_depths(inverse)


def median_depths(inverse: list[list[np.ndarray]]) -> np.ndarray:
    """Per keyframe, the scene depth at which its baselines are judged: 1 / the median of its
    matches' inverse depths (NaN without matches or with a median behind the camera)."""
    depths = np.full(len(inverse), np.nan)
    for k, values in enumerate(inverse):
        values = np.concatenate(values) if values else np.zeros(0)
        if len(values):
            median = float(np.median(values))
            depths[k] = 1.0 / median if median > 0 else np.nan
    return depths


def select_wide_pairs(world_from_camera, cameras, depths, pairs, num_wide_pairs: int, angle_deg: float, min_overlap: float):
    """Pairs for triangulation angle, added to ``pairs``: for each keyframe the ``num_wide_pairs``
    keyframes whose views overlap (:func:`view_overlap` >= ``min_overlap``) and whose baseline,
    at the two keyframes' scene depth, is closest to a triangulation angle of ``angle_deg``.
    Nearest centres alone give a camera turning in place baselines of millimetres: tracks whose
    rays are all below the angle threshold."""
    existing = {tuple(p) for p in pairs}
    num = len(world_from_camera)
    known = np.isfinite(depths)
    if num < 2 or num_wide_pairs <= 0 or not known.any():
        return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    depths = np.where(known, depths, np.median(depths[known]))
    K = np.stack([c.K for c in cameras])
    size = np.array([[c.width, c.height] for c in cameras], dtype=np.float64)
    for i in range(num):
        chosen = wide_partners(world_from_camera, K, size, depths, i, num_wide_pairs, angle_deg, min_overlap)
        existing.update((min(i, int(j)), max(i, int(j))) for j in chosen)
    return np.array(sorted(existing), dtype=np.int64).reshape(-1, 2)


def wide_partners(world_from_camera, K, size, depths, i: int, num_wide_pairs: int, angle_deg: float, min_overlap: float, batch: int = 64):
    """Keyframe i's wide partners (:func:`select_wide_pairs`): every keyframe in order of how close
    its triangulation angle comes to ``angle_deg`` (stable), the first ``num_wide_pairs`` whose
    views overlap. The overlap is computed a batch at a time until they are found: O(K log K) per
    keyframe instead of the overlap with all K (measured 6.6 ms instead of 492 ms at K = 10,000)."""
    centres = world_from_camera[:, :3, 3]
    baseline = np.linalg.norm(centres - centres[i], axis=1)
    angle = 2.0 * np.arctan2(0.5 * baseline, 0.5 * (depths + depths[i]))
    possible = baseline > 0
    possible[i] = False
    candidates = np.flatnonzero(possible)
    order = candidates[np.argsort(np.abs(angle[candidates] - np.radians(angle_deg)), kind="stable")]
    chosen: list = []
    for start in range(0, len(order), batch):
        js = order[start : start + batch]
        chosen.extend(js[view_overlap_arrays(world_from_camera, K, size, i, js=js) >= min_overlap].tolist())
        if len(chosen) >= num_wide_pairs:
            break
    return np.array(chosen[:num_wide_pairs], dtype=np.int64)


def match_ratio_mutual(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float, return_distance: bool = False):
    """Mutual nearest neighbours passing Lowe's ratio test: int64 Mx2 (index in a, index in b),
    and with ``return_distance`` their L2 descriptor distances."""
    if len(desc_a) == 0 or len(desc_b) < 2:
        empty = np.zeros((0, 2), dtype=np.int64)
        return (empty, np.zeros(0)) if return_distance else empty
    a = desc_a.astype(np.float32)
    b = desc_b.astype(np.float32)
    # Squared distances built in place (temporaries of 2k x 2k cost more than the matmul).
    d2 = a @ b.T
    d2 *= -2.0
    d2 += (a * a).sum(1)[:, None]
    d2 += (b * b).sum(1)[None]
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(len(a))
    # argmin, then the min with the best masked: 5x faster than argpartition on 2k x 2k.
    nearest = np.argmin(d2, axis=1)
    best = d2[rows, nearest].copy()
    column_min = d2.min(axis=0)  # min along axis 0 is fast; argmin along it is not
    d2[rows, nearest] = np.inf
    second = d2.min(axis=1)
    keep = best < (ratio * ratio) * second  # ratio on distances = ratio^2 on squared distances
    mutual = best <= column_min[nearest]
    index = np.flatnonzero(keep & mutual)
    pairs = np.stack([index, nearest[index]], axis=1).astype(np.int64)
    return (pairs, np.sqrt(best[index])) if return_distance else pairs


def fundamental_from_poses(camera_from_world_a, K_a, camera_from_world_b, K_b) -> np.ndarray:
    """F with ``x_b^T F x_a = 0`` for pixels (hierloc convention) of the same point."""
    b_from_a = camera_from_world_b @ invert_pose(camera_from_world_a)
    R, t = b_from_a[:3, :3], b_from_a[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K_b).T @ (tx @ R) @ np.linalg.inv(K_a)


def sampson_distance(F: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray) -> np.ndarray:
    """First-order geometric distance (pixels) of correspondences to the epipolar geometry."""
    ha = np.column_stack([xy_a, np.ones(len(xy_a))])
    hb = np.column_stack([xy_b, np.ones(len(xy_b))])
    Fa = ha @ F.T
    Fb = hb @ F
    numerator = np.einsum("ij,ij->i", hb, Fa) ** 2
    denominator = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2
    return np.sqrt(numerator / np.maximum(denominator, 1e-300))


@dataclass
class Geometry:
    """Known poses, shifted to the cameras' centroid: keeps the DLT well conditioned for maps in
    large coordinates (UTM). Points are shifted back (``+ origin``) before they are stored."""

    world_from_camera: np.ndarray  # Kx4x4, as given
    origin: np.ndarray
    camera_from_world: np.ndarray  # Kx4x4, shifted world
    K: np.ndarray  # Kx3x3, working resolution
    centres: np.ndarray  # Kx3, shifted world

    @classmethod
    def of(cls, world_from_camera: np.ndarray, keyframes: list) -> "Geometry":
        origin = world_from_camera[:, :3, 3].mean(axis=0)
        shifted = world_from_camera.copy()
        shifted[:, :3, 3] -= origin
        camera_from_world = np.stack([invert_pose(T) for T in shifted])
        return cls(world_from_camera, origin, camera_from_world, np.stack([kf.camera.K for kf in keyframes]), shifted[:, :3, 3])
