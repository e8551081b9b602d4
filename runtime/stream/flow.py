"""A tracking rung without a feature extraction (issue 31): pyramidal Lucas-Kanade optical flow.

The last successful frame's PnP inliers (2D keypoints, each with its map point id and 3D point) are
tracked into the new image with OpenCV's ``calcOpticalFlowPyrLK``. Each track starts where the motion
model's predicted pose projects its 3D point (``OPTFLOW_USE_INITIAL_FLOW``), so the search starts near
the answer; a forward-backward check (track back into the previous image, drop tracks that do not come
back within ``stream.flow_max_error_px``) removes tracks that slid onto another corner. The tracked
2D-3D pairs then go to the localizer's PnP stage (:class:`hierloc.localize.pose.PoseStage`); the
tracker (:mod:`hierloc.stream.tracking`) accepts the pose on the same rule as a guided pass
(``stream.min_inliers`` inliers, consistent with the motion model), else the frame falls back to a
SIFT pass, as a failed tracked frame does.

:class:`FlowTracks` is what one frame hands the next: its grayscale image and inlier set (2D in
the image's OpenCV pixels), kept only from a frame with a consistent pose; the set only shrinks
along a run of flow frames, so at most ``stream.flow_max_frames`` run before a SIFT pass refreshes it.
OpenCV 5.1's Python binding takes no prebuilt pyramid (``buildOpticalFlowPyramid``'s list is refused as
``prevImg``), so each call builds its own from the two images.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import OPENCV_PIXEL_OFFSET
from .guided import project_points


@dataclass
class FlowTracks:
    """The tracks one frame leaves for the next: ``gray`` (its grayscale image), ``points_2d`` (N x 2
    float32, OpenCV pixels of that image), ``point_ids`` (N map point ids), ``points_3d`` (N x 3
    float64, world), ``flow_frames``: flow frames since a SIFT pass."""

    gray: np.ndarray
    points_2d: np.ndarray
    point_ids: np.ndarray
    points_3d: np.ndarray
    flow_frames: int = 0

    def __len__(self) -> int:
        return len(self.point_ids)


@dataclass
class FlowResult:
    """Tracks that survived a frame: ``points_2d`` (M x 2 float64, hierloc pixels of the new image),
    their ``point_ids``, ``points_3d`` and forward-backward ``errors`` (px, PROSAC's order), and how
    many were tried."""

    points_2d: np.ndarray
    point_ids: np.ndarray
    points_3d: np.ndarray
    tried: int
    errors: np.ndarray


class FlowTracker:
    """``FlowTracker(config)`` with a profile's :class:`~hierloc.config.StreamConfig` (``flow_window_px``,
    ``flow_levels``, ``flow_max_error_px``): :meth:`keep` a frame's inliers, :meth:`track` them into the
    next image."""

    def __init__(self, config):
        self.window = (int(config.flow_window_px), int(config.flow_window_px))
        self.levels = int(config.flow_levels)
        self.max_error_px = float(config.flow_max_error_px)
        self.criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)

    def keep(self, gray, camera, working_camera, points_2d, point_ids, points_3d, flow_frames: int = 0):
        """A frame's inliers as :class:`FlowTracks` (None without any): ``points_2d`` in hierloc pixels
        of ``working_camera`` (the features' working image), moved to ``camera``'s (the image given)."""
        if points_2d is None or point_ids is None or points_3d is None or not len(point_ids):
            return None
        points = np.asarray(points_2d, np.float64).reshape(-1, 2)
        if working_camera is not None and working_camera != camera:
            to_original = camera.K @ np.linalg.inv(working_camera.K)
            points = points @ to_original[:2, :2].T + to_original[:2, 2]
        return FlowTracks(
            np.ascontiguousarray(gray),
            (points - OPENCV_PIXEL_OFFSET).astype(np.float32),
            np.asarray(point_ids).copy(),
            np.asarray(points_3d, np.float64).reshape(-1, 3).copy(),
            int(flow_frames),
        )

    def initial_positions(self, tracks: FlowTracks, camera, camera_from_world) -> np.ndarray:
        """Where each track starts in the new image (OpenCV pixels, float32): its 3D point projected
        with the predicted pose, or its previous position where that projection is behind the camera
        or off the image."""
        start = tracks.points_2d.copy()
        if camera_from_world is None:
            return start
        uv, kept = project_points(tracks.points_3d, np.asarray(camera_from_world, np.float64), camera, 0.0)  # guided matching's
        start[kept] = uv - OPENCV_PIXEL_OFFSET
        return start

    def track(self, tracks: FlowTracks, gray: np.ndarray, camera, camera_from_world=None) -> FlowResult:
        """``tracks`` into ``gray`` (the new image, the size of the kept one): the tracks whose
        forward and backward flow both converged and came back within ``flow_max_error_px``."""
        empty = FlowResult(np.zeros((0, 2)), tracks.point_ids[:0], tracks.points_3d[:0], len(tracks), np.zeros(0))
        if not len(tracks):
            return empty
        if tracks.gray.shape[:2] != gray.shape[:2]:
            return empty  # another image size: nothing to follow
        previous, current = tracks.gray, np.ascontiguousarray(gray)
        start = self.initial_positions(tracks, camera, camera_from_world)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        options = dict(winSize=self.window, maxLevel=self.levels, criteria=self.criteria, flags=flags)
        forward, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, tracks.points_2d, start.copy(), **options)
        back, back_status, _ = cv2.calcOpticalFlowPyrLK(current, previous, forward, tracks.points_2d.copy(), **options)
        error = np.linalg.norm(back.reshape(-1, 2) - tracks.points_2d, axis=1)
        forward = forward.reshape(-1, 2)
        height, width = gray.shape[:2]
        inside = (forward[:, 0] >= 0) & (forward[:, 0] < width) & (forward[:, 1] >= 0) & (forward[:, 1] < height)
        good = (status.ravel() == 1) & (back_status.ravel() == 1) & (error <= self.max_error_px) & inside
        return FlowResult(
            forward[good].astype(np.float64) + OPENCV_PIXEL_OFFSET,
            tracks.point_ids[good],
            tracks.points_3d[good],
            len(tracks),
            error[good],
        )


def flow_frame(flow: FlowTracker, tracks: FlowTracks, gray, camera, camera_from_world, pose_stage, budget, profiler, min_tracks: int = 0):
    """One flow frame: ``tracks`` into ``gray`` (the profiler's ``features`` stage: the frame's 2D
    measurements are the tracks), then ``pose_stage``'s PnP on the
    tracked 2D-3D pairs (stage ``pnp``, the budget's RANSAC cap): ``(SearchOutcome, FlowResult)``,
    the outcome's path ``flow``, its inliers in ``camera``'s pixels; no pose: its reason says why.
    Fewer than ``min_tracks`` surviving tracks: no PnP (it could not give the inliers asked)."""
    from ..localize.places import SearchOutcome

    with profiler.stage("features"):
        flowed = flow.track(tracks, gray, camera, camera_from_world)
    count = len(flowed.point_ids)
    outcome = SearchOutcome(num_matches=count, tried=1)
    if not count or count < min_tracks:
        outcome.reason = f"flow: {count} of {flowed.tried} tracks survived (< {max(min_tracks, 1)})"
        return outcome, flowed
    iterations = budget.pose_iterations(count, int(budget.knobs.pose_iterations))
    estimate, why, _ = pose_stage.solve(flowed.points_2d, flowed.points_3d, flowed.errors, camera, "flow", budget.deadline, iterations)
    if estimate is None:
        outcome.reason = why
        return outcome, flowed
    inliers = estimate.inliers
    outcome.estimate, outcome.path = estimate, "flow"
    outcome.inliers_2d, outcome.inliers_3d = flowed.points_2d[inliers].copy(), flowed.points_3d[inliers].copy()
    outcome.inlier_ids = flowed.point_ids[inliers].copy()
    return outcome, flowed
