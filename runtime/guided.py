"""Guided 2D-3D matching (issue 19): with a predicted pose, a query keypoint is compared only with
the map points that project within ``stream.search_radius_px`` of it, not with every point of the
place.

The place's points are projected with the predicted ``camera_from_world`` into the working image
(points behind the camera or farther than the radius outside the image are dropped), bucketed
into a grid of radius-sized cells (a counting sort), and each keypoint scans the 3 x 3 cells around
it. The rules are the matcher's (:mod:`hierloc.matching`): nearest neighbour in L2 among the points
in the window, Lowe's ratio test ``d1 < ratio * d2`` against every point scanned
(``wide_ratio``, ``stream.ratio_neighbourhood``: the window alone holds few competitors, so a
wrong point near the prediction would pass) or the window's only, and with ``matching.rule:
mutual`` the point's nearest keypoint (among the keypoints whose window holds it) must be that
keypoint. A keypoint with no second neighbour passes the ratio test, and its PROSAC quality is
set to ``ratio`` (ranked behind the clear matches). The point descriptors
are the medoids (``points_descriptor``), whatever ``matching.descriptors`` says.

Buffers are allocated once for ``features.max_keypoints`` keypoints and ``max_points`` points;
the kernel is numba (``cache=True``), compiled in :meth:`GuidedMatcher.warm_up`.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from .matching import Matches
from .numba_setup import njit

#: points nearer than this (metres, camera z) are not projected
MIN_DEPTH_M = 1e-3


@njit(cache=True, nogil=True)
def _bucket(uv, cell, grid_w, grid_h, cell_start, order):
    """Counting sort of the projected points into grid cells: ``order[cell_start[c]:cell_start[c+1]]``
    are the points of cell ``c`` (row-major)."""
    num_cells = grid_w * grid_h
    for c in range(num_cells + 1):
        cell_start[c] = 0
    n = uv.shape[0]
    for j in range(n):
        cx = min(max(int(uv[j, 0] // cell), 0), grid_w - 1)
        cy = min(max(int(uv[j, 1] // cell), 0), grid_h - 1)
        cell_start[cy * grid_w + cx + 1] += 1
    for c in range(num_cells):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:num_cells].copy()
    for j in range(n):
        cx = min(max(int(uv[j, 0] // cell), 0), grid_w - 1)
        cy = min(max(int(uv[j, 1] // cell), 0), grid_h - 1)
        c = cy * grid_w + cx
        order[fill[c]] = j
        fill[c] += 1


@njit(cache=True, nogil=True)
def guided_match_kernel(
    keypoints,
    query_descriptors,
    uv,
    point_ids,
    point_descriptors,
    radius,
    ratio,
    mutual,
    wide_ratio,
    grid_w,
    grid_h,
    cell_start,
    order,
    point_best,
    best1,
    best2,
    index1,
    out_query,
    out_point,
    out_distance,
    out_ratio,
):
    """Match each keypoint to the points projected within ``radius`` of it (``uv[j]`` is the pixel
    of map point ``point_ids[j]``, whose descriptor is ``point_descriptors[point_ids[j]]``).
    ``best1``, ``best2``, ``index1``: per-keypoint work buffers (at least the keypoints), and
    ``point_best`` per projected point. Returns the number of matches written to ``out_*``
    (``out_point``: map point ids)."""
    num_queries = keypoints.shape[0]
    num_points = uv.shape[0]
    dim = query_descriptors.shape[1]
    radius_sq = radius * radius
    for j in range(num_points):
        point_best[j] = np.inf
    for i in range(num_queries):
        best1[i] = np.inf
        best2[i] = np.inf
        index1[i] = -1
    for i in range(num_queries):
        x = keypoints[i, 0]
        y = keypoints[i, 1]
        cx = int(x // radius)
        cy = int(y // radius)
        for gy in range(max(cy - 1, 0), min(cy + 2, grid_h)):
            for gx in range(max(cx - 1, 0), min(cx + 2, grid_w)):
                c = gy * grid_w + gx
                for k in range(cell_start[c], cell_start[c + 1]):
                    j = order[k]
                    du = uv[j, 0] - x
                    dv = uv[j, 1] - y
                    inside = du * du + dv * dv <= radius_sq
                    if not inside and not wide_ratio:
                        continue
                    p = point_ids[j]
                    d = 0.0
                    for f in range(dim):
                        e = np.float32(query_descriptors[i, f]) - np.float32(point_descriptors[p, f])
                        d += e * e
                    # top two over every point scanned; the nearest must lie in the window
                    if d < best1[i]:
                        best2[i] = best1[i]
                        best1[i] = d
                        index1[i] = j if inside else -1
                    elif d < best2[i]:
                        best2[i] = d
                    if inside and d < point_best[j]:
                        point_best[j] = d
    ratio_sq = ratio * ratio
    count = 0
    for i in range(num_queries):
        j = index1[i]
        if j < 0:
            continue
        if not best1[i] < ratio_sq * best2[i]:
            continue
        if mutual and best1[i] > point_best[j]:
            continue
        out_query[count] = i
        out_point[count] = point_ids[j]
        distance = np.sqrt(best1[i])
        out_distance[count] = distance
        if np.isfinite(best2[i]) and best2[i] > 0:
            out_ratio[count] = distance / np.sqrt(best2[i])
        else:
            out_ratio[count] = ratio
        count += 1
    return count


def project_points(points_xyz: np.ndarray, camera_from_world: np.ndarray, camera, margin_px: float):
    """Pixels of the points in front of the camera that land within ``margin_px`` of the image:
    ``(uv float64 Mx2, kept indices into points_xyz)``; distortion through OpenCV."""
    R = camera_from_world[:3, :3]
    t = camera_from_world[:3, 3]
    points_camera = points_xyz @ R.T + t
    front = np.flatnonzero(points_camera[:, 2] > MIN_DEPTH_M)
    points_camera = points_camera[front]
    K = camera.K
    distortion = camera.distortion
    if np.any(distortion):
        uv, _ = cv2.projectPoints(points_camera.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, distortion)
        uv = uv.reshape(-1, 2)
    else:
        uv = points_camera[:, :2] / points_camera[:, 2:3] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
    inside = (
        (uv[:, 0] >= -margin_px) & (uv[:, 0] < camera.width + margin_px) & (uv[:, 1] >= -margin_px) & (uv[:, 1] < camera.height + margin_px)
    )
    return np.ascontiguousarray(uv[inside]), front[inside]


class GuidedMatcher:
    """:class:`hierloc.matching.PlaceMatcher` for one frame: :meth:`prepare` with the frame's
    features and predicted pose, then :meth:`match` a place (its points projected, each keypoint
    compared with the points in its window). ``last_ms``: the last match's time (projection
    included); ``last_candidates``: the points projected into the image."""

    def __init__(self, map, matching_config, search_radius_px: float, max_keypoints: int, max_points: int, wide_ratio: bool = False):
        self.points_xyz = np.asarray(map.points_xyz, dtype=np.float64)
        descriptors = np.asarray(map.points_descriptor)
        # numba has no float16 arithmetic: XFeat's half-precision medoids are widened once
        self.points_descriptor = descriptors.astype(np.float32) if descriptors.dtype == np.float16 else descriptors
        self.config = matching_config
        self.radius = float(search_radius_px)
        self.mutual = matching_config.rule == "mutual"
        self.wide_ratio = bool(wide_ratio)
        capacity = max(int(max_keypoints), 1)
        self.match_query = np.empty(capacity, np.int64)
        self.match_point = np.empty(capacity, np.int64)
        self.match_distance = np.empty(capacity, np.float32)
        self.match_ratio = np.empty(capacity, np.float32)
        self._best1 = np.empty(capacity, np.float64)
        self._best2 = np.empty(capacity, np.float64)
        self._index1 = np.empty(capacity, np.int64)
        self._point_best = np.empty(max(int(max_points), 1), np.float64)
        self._order = np.empty(max(int(max_points), 1), np.int64)
        self._cells = np.zeros(1, np.int64)
        self._features = None
        self._camera_from_world = None
        self.last_ms = 0.0
        self.last_candidates = 0

    def warm_up(self) -> None:
        """Compile (or load) the kernels for the map's descriptor dtype and a float32 query."""
        dim = self.points_descriptor.shape[1] if self.points_descriptor.ndim == 2 else 128
        for dtype in (np.float32, np.uint8):
            keypoints = np.zeros((1, 2), np.float64)
            query = np.zeros((1, dim), dtype)
            self._run(keypoints, query, np.zeros((1, 2)), np.zeros(1, np.int64), 64, 64)

    def prepare(self, features, camera_from_world: np.ndarray) -> None:
        self._features = features
        self._camera_from_world = np.asarray(camera_from_world, dtype=np.float64)

    def match(self, query_descriptors: np.ndarray, place, epsilon: float = 0.0) -> Matches:
        """Matches of the prepared frame's keypoints to the ``place``'s points near their predicted pixels."""
        if self._features is None:
            raise RuntimeError("GuidedMatcher.match before prepare()")
        started = time.perf_counter()
        features = self._features
        camera = features.camera
        ids = np.asarray(place.point_indices, dtype=np.int64)
        if len(ids) > len(self._point_best):
            ids = ids[: len(self._point_best)]
        uv, kept = project_points(self.points_xyz[ids], self._camera_from_world, camera, self.radius)
        self.last_candidates = len(kept)
        count = 0
        if len(kept) and len(features):
            count = self._run(
                np.ascontiguousarray(features.keypoints, dtype=np.float64),
                query_descriptors,
                uv,
                ids[kept],
                camera.width,
                camera.height,
            )
        self.last_ms = (time.perf_counter() - started) * 1e3
        return Matches(self.match_query[:count], self.match_point[:count], self.match_distance[:count], self.match_ratio[:count])

    def _run(self, keypoints, query_descriptors, uv, point_ids, width: int, height: int) -> int:
        grid_w = max(int(np.ceil((width + 2 * self.radius) / self.radius)), 1)
        grid_h = max(int(np.ceil((height + 2 * self.radius) / self.radius)), 1)
        if len(self._cells) < grid_w * grid_h + 1:
            self._cells = np.zeros(grid_w * grid_h + 1, np.int64)
        # The grid starts one radius left of and above the image (points in the margin): shift both.
        shift = self.radius
        uv_shifted = uv + shift
        keypoints_shifted = keypoints[: len(self.match_query)] + shift
        _bucket(uv_shifted, self.radius, grid_w, grid_h, self._cells, self._order)
        return int(
            guided_match_kernel(
                keypoints_shifted,
                query_descriptors[: len(keypoints_shifted)],
                uv_shifted,
                point_ids,
                self.points_descriptor,
                self.radius,
                float(self.config.ratio),
                self.mutual,
                self.wide_ratio,
                grid_w,
                grid_h,
                self._cells,
                self._order,
                self._point_best,
                self._best1,
                self._best2,
                self._index1,
                self.match_query,
                self.match_point,
                self.match_distance,
                self.match_ratio,
            )
        )
