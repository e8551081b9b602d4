"""Guided 2D-3D matching (issue 19): with a predicted pose, a query keypoint is compared only with
the map points that project within ``stream.search_radius_px`` of it, not with every point of the
place.

The place's points are projected with the predicted ``camera_from_world`` into the working image
(points behind the camera or farther than the radius outside the image are dropped), bucketed
into a grid of radius-sized cells (a counting sort), and each keypoint scans the 3 x 3 cells around
it. The rules are the matcher's (:mod:`hierloc.localize.matching`): nearest neighbour in L2 among the points
in the window, Lowe's ratio test ``d1 < ratio * d2`` against every point scanned
(``wide_ratio``, ``stream.ratio_neighbourhood``: the window alone holds few competitors, so a
wrong point near the prediction would pass) or the window's only, and with ``matching.rule:
mutual`` the point's nearest keypoint (among the keypoints whose window holds it) must be that
keypoint. A keypoint with no second neighbour passes the ratio test, and its PROSAC quality is
set to ``ratio`` (ranked behind the clear matches). The point descriptors
are the medoids (``points_descriptor``), whatever ``matching.descriptors`` says.

Buffers are allocated once for ``features.max_keypoints`` keypoints and ``max_points`` points;
the kernels are numba (``cache=True``), compiled in :meth:`GuidedMatcher.warm_up`. The projected
points are copied in cell order with float32 descriptors, so each cell is a run of contiguous
rows and the distance loop vectorizes (issue 31: 45 ms p50 as a scalar loop over scattered rows).
"""

from __future__ import annotations

import contextlib
import time

import cv2
import numpy as np

from ..localize.matching import Matches
from ..localize.pose import accepted, refine_pose
from ..numba_setup import njit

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
def _gather_sorted(order, uv, point_ids, point_descriptors, sorted_uv, sorted_ids, sorted_descriptors):
    """The projected points in cell order, their descriptors as contiguous rows (as the map stores
    them: uint8 for SIFT, a quarter of float32's bytes): the kernel then reads each cell's points from
    consecutive memory (the map's rows are scattered)."""
    dim = sorted_descriptors.shape[1]
    for k in range(order.shape[0]):
        j = order[k]
        sorted_uv[k, 0] = uv[j, 0]
        sorted_uv[k, 1] = uv[j, 1]
        p = point_ids[j]
        sorted_ids[k] = p
        for f in range(dim):
            sorted_descriptors[k, f] = point_descriptors[p, f]


@njit(cache=True, nogil=True, fastmath=True)
def _scan_points(query, q0, count, uv, descriptors, start, stop, radius_sq, wide_ratio, keypoints, best1, best2, index1, point_best):
    """Keypoints ``q0 .. q0 + count - 1`` (``count`` <= 4, one cell's: the same window) against the
    points ``start:stop``: each point's row is read once for the four, four sums in one loop (written out
    here and in :func:`hierloc.localize.match_index._scan_word`: a shared numba helper returning the four
    sums ran 24 % slower, 0.73 -> 0.90 ms a call, even inlined)."""
    dim = query.shape[1]
    last = q0 + count - 1
    q1 = min(q0 + 1, last)
    q2 = min(q0 + 2, last)
    q3 = min(q0 + 3, last)
    for k in range(start, stop):
        d0 = np.float32(0.0)
        d1 = np.float32(0.0)
        d2 = np.float32(0.0)
        d3 = np.float32(0.0)
        for f in range(dim):
            x = np.float32(descriptors[k, f])  # uint8 rows widened as read, exactly
            e0 = query[q0, f] - x
            e1 = query[q1, f] - x
            e2 = query[q2, f] - x
            e3 = query[q3, f] - x
            d0 += e0 * e0
            d1 += e1 * e1
            d2 += e2 * e2
            d3 += e3 * e3
        for j in range(count):
            d = d0 if j == 0 else (d1 if j == 1 else (d2 if j == 2 else d3))
            i = q0 + j
            du = uv[k, 0] - keypoints[i, 0]
            dv = uv[k, 1] - keypoints[i, 1]
            inside = du * du + dv * dv <= radius_sq
            if not inside and not wide_ratio:
                continue
            # top two over every point scanned; the nearest must lie in the window
            if d < best1[i]:
                best2[i] = best1[i]
                best1[i] = d
                index1[i] = k if inside else -1
            elif d < best2[i]:
                best2[i] = d
            # a select, not a branch: ``inside`` is a coin toss the branch predictor loses (~40 % of the kernel)
            point_best[k] = min(point_best[k], d if inside else np.float32(np.inf))


@njit(cache=True, nogil=True, fastmath=True)
def guided_match_kernel(
    keypoints,
    query,
    keypoint_of_row,
    uv,
    point_ids,
    descriptors,
    radius,
    ratio,
    mutual,
    wide_ratio,
    grid_w,
    grid_h,
    cell_start,
    point_best,
    best1,
    best2,
    index1,
    row_of_keypoint,
    out_query,
    out_point,
    out_distance,
    out_ratio,
):
    """Match each keypoint to the points projected within ``radius`` of it. The points come in
    cell order (:func:`_bucket`, :func:`_gather_sorted`): ``uv[k]`` is the pixel of map point
    ``point_ids[k]``, ``descriptors[k]`` its float32 descriptor, cell ``c`` holds rows
    ``cell_start[c]:cell_start[c + 1]``. The keypoints come in cell order too: row ``r`` of
    ``keypoints`` / ``query`` (float32 descriptors) is keypoint ``keypoint_of_row[r]``, so the
    keypoints of one cell, which share their 3 x 3 cells, are scanned four at a time
    (:func:`_scan_points`; issue 31: the tracked frame's matching was a distance loop per pair).
    Squared distances in float32 over contiguous rows (vectorized: ``fastmath``). ``best1``,
    ``best2``, ``index1``: per-row work buffers, ``row_of_keypoint`` per keypoint, ``point_best``
    per projected point. Returns the number of matches written to ``out_*`` in keypoint order
    (``out_query``: keypoint indices, ``out_point``: map point ids)."""
    num_queries = keypoints.shape[0]
    num_points = uv.shape[0]
    radius_sq = radius * radius
    for k in range(num_points):
        point_best[k] = np.inf
    for r in range(num_queries):
        best1[r] = np.inf
        best2[r] = np.inf
        index1[r] = -1
        row_of_keypoint[keypoint_of_row[r]] = r
    r = 0
    while r < num_queries:
        cx = int(keypoints[r, 0] // radius)
        cy = int(keypoints[r, 1] // radius)
        end = r + 1
        while end < num_queries and int(keypoints[end, 0] // radius) == cx and int(keypoints[end, 1] // radius) == cy:
            end += 1
        x0 = max(cx - 1, 0)
        x1 = min(cx + 2, grid_w)
        if x0 < x1:
            for gy in range(max(cy - 1, 0), min(cy + 2, grid_h)):
                # a row's three cells are consecutive rows of the sorted points
                start = cell_start[gy * grid_w + x0]
                stop = cell_start[gy * grid_w + x1]
                for q0 in range(r, end, 4):
                    group = min(4, end - q0)
                    _scan_points(
                        query, q0, group, uv, descriptors, start, stop, radius_sq, wide_ratio, keypoints, best1, best2, index1, point_best
                    )
        r = end
    ratio_sq = ratio * ratio
    count = 0
    for i in range(num_queries):
        r = row_of_keypoint[i]
        k = index1[r]
        if k < 0:
            continue
        if not best1[r] < ratio_sq * best2[r]:
            continue
        if mutual and best1[r] > point_best[k]:
            continue
        out_query[count] = i
        out_point[count] = point_ids[k]
        distance = np.sqrt(best1[r])
        out_distance[count] = distance
        if np.isfinite(best2[r]) and best2[r] > 0:
            out_ratio[count] = distance / np.sqrt(best2[r])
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
    """:class:`hierloc.localize.matching.PlaceMatcher` for one frame: :meth:`prepare` with the frame's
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
        self._best1 = np.empty(capacity, np.float32)
        self._best2 = np.empty(capacity, np.float32)
        self._index1 = np.empty(capacity, np.int64)
        self._keypoint_of_row = np.empty(capacity, np.int64)
        self._row_of_keypoint = np.empty(capacity, np.int64)
        self._sorted_keypoints = np.empty((capacity, 2), np.float64)
        dim = self.points_descriptor.shape[1] if self.points_descriptor.ndim == 2 else 128
        self._query = np.empty((capacity, dim), np.float32)
        points = max(int(max_points), 1)
        self._point_best = np.empty(points, np.float32)
        self._order = np.empty(points, np.int64)
        self._sorted_uv = np.empty((points, 2), np.float64)
        self._sorted_ids = np.empty(points, np.int64)
        stored = np.uint8 if self.points_descriptor.dtype == np.uint8 else np.float32
        self._sorted_descriptors = np.empty((points, dim), stored)  # the kernel widens uint8 as it reads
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
        count = len(uv)
        _bucket(uv_shifted, self.radius, grid_w, grid_h, self._cells, self._order)
        sorted_uv, sorted_ids, descriptors = self._sorted_uv[:count], self._sorted_ids[:count], self._sorted_descriptors[:count]
        _gather_sorted(self._order[:count], uv_shifted, point_ids, self.points_descriptor, sorted_uv, sorted_ids, descriptors)
        # the keypoints in cell order too (row-major, as the grid), a cell's keypoints in their own order
        num_keypoints = len(keypoints_shifted)
        cell_x = (keypoints_shifted[:, 0] // self.radius).astype(np.int64)
        cells = (keypoints_shifted[:, 1] // self.radius).astype(np.int64) * (grid_w + 2) + cell_x
        keypoint_of_row = self._keypoint_of_row[:num_keypoints]
        keypoint_of_row[...] = np.argsort(cells, kind="stable")
        sorted_keypoints = self._sorted_keypoints[:num_keypoints]
        np.take(keypoints_shifted, keypoint_of_row, axis=0, out=sorted_keypoints)
        query = self._query[:num_keypoints]
        query[...] = query_descriptors[:num_keypoints][keypoint_of_row]
        return int(
            guided_match_kernel(
                sorted_keypoints,
                query,
                keypoint_of_row,
                sorted_uv,
                sorted_ids,
                descriptors,
                self.radius,
                float(self.config.ratio),
                self.mutual,
                self.wide_ratio,
                grid_w,
                grid_h,
                self._cells,
                self._point_best,
                self._best1,
                self._best2,
                self._index1,
                self._row_of_keypoint,
                self.match_query,
                self.match_point,
                self.match_distance,
                self.match_ratio,
            )
        )


def second_pass_due(outcome, config, budget) -> bool | None:
    """Whether a tracked frame's first guided pass (``outcome``) is followed by a second from its pose:
    None when none is wanted (no pose, or ``stream.refine_below_inliers`` inliers or more); True when
    the pose has fewer than ``stream.min_inliers`` (without it the frame fails: the full place search
    costs more; under a governor's budget fewer than ``stream.budget_min_inliers``, as a weaker pose
    stands there when the place search does not fit) or the frame's budget predicts the second pass
    ends before its deadline (``second_pass_fits``, predicted at the first pass's matching + PnP time:
    the second, in a window no larger, costs no more); False: wanted, but it does not fit (the first
    pass's pose stands). Issue 31: kitti07 under half the free stream's p50 (7.7 ms, 240 x 72 frames of
    60-99 inliers), the second pass forced below 100: 13 % of frames over the budget; not: 5 %, R@5cm 100 % both."""
    estimate = outcome.estimate
    if estimate is None or estimate.num_inliers >= config.refine_below_inliers:
        return None
    must = config.min_inliers
    if config.budget_min_inliers and getattr(budget, "governor", None) is not None:
        must = min(must, config.budget_min_inliers)
    if estimate.num_inliers < must or not outcome.trials:
        return True
    fits = getattr(budget, "second_pass_fits", None)
    first = outcome.trials[-1]
    return True if fits is None else bool(fits(first.match_ms + first.pnp_ms))


class SeededPose:
    """The second guided pass's pose stage (``stream.refine_seeded``): that pass matches with the first
    pass's pose, so its matches are mostly inliers of a pose known already; instead of RANSAC, the
    matches within the reprojection threshold of that pose (:attr:`seed`, ``camera_from_world``) are
    refined as a RANSAC pose is (:func:`hierloc.localize.pose.refine_pose`). With no seed, or too few
    matches near it: the wrapped :class:`~hierloc.localize.pose.PoseStage`'s RANSAC. ``seeded``
    counts the poses refined from a seed (what tests and benchmarks read)."""

    def __init__(self, stage):
        self.stage = stage
        self.seed: np.ndarray | None = None
        self.seeded = 0

    config = property(lambda self: self.stage.config)
    accept = property(lambda self: self.stage.accept)

    def need(self, num_matches: int) -> int:
        return self.stage.need(num_matches)

    def solve(self, points_2d, points_3d, quality, camera, label: str, deadline=None, iterations: int | None = None):
        """As :meth:`PoseStage.solve <hierloc.localize.pose.PoseStage.solve>`: (estimate or None, why, iterations)."""
        seed, self.seed = self.seed, None  # one seed, one solve
        if seed is None:
            return self.stage.solve(points_2d, points_3d, quality, camera, label, deadline, iterations)
        num_matches = len(points_2d)
        need = self.stage.need(num_matches)
        if num_matches < need:
            return None, f"{label}: {num_matches} matches (< {need})", 0
        profiler = self.stage.profiler
        with profiler.stage("pnp") if profiler is not None else contextlib.nullcontext():
            estimate = refine_pose(points_2d, points_3d, camera, self.stage.config, seed)
        if not estimate.success or not accepted(estimate.num_inliers, num_matches, self.stage.accept):
            return self.stage.solve(points_2d, points_3d, quality, camera, label, deadline, iterations)
        self.seeded += 1
        return estimate, "", 1  # one "iteration": the seed (the Trial's 0 means no PnP ran)
