"""A camera stream's motion model and the rules that judge its poses (:mod:`hierloc.stream.tracking` runs
them): the constant-velocity prediction from the last two consistent poses, whether a new pose
agrees with it (speed, rotation, deviation), and whether a chain of relocalized poses that agree
with each other also carries the evidence that confirms it (inliers, shared points; issue 28)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import rotation_angle_deg

#: rotation noise a consistent pose may have beyond ``max_angular_speed * dt`` (degrees)
ROTATION_SLACK_DEG = 2.0
#: the smallest time step the motion model divides by (seconds): two frames with one stamp
MIN_DT_S = 1e-3


@dataclass(frozen=True)
class StampedPose:
    stamp: float
    world_from_camera: np.ndarray


def predict(history, stamp: float) -> np.ndarray:
    """The constant-velocity pose at ``stamp`` from the last one or two poses of ``history``
    (oldest first): the position moves on at the last velocity, the rotation turns on at the
    last angular velocity (about the camera's own axes); one pose: it stays."""
    last = history[-1]
    if len(history) < 2:
        return last.world_from_camera.copy()
    before = history[-2]
    span = max(last.stamp - before.stamp, MIN_DT_S)
    s = (stamp - last.stamp) / span
    T0, T1 = before.world_from_camera, last.world_from_camera
    predicted = np.eye(4)
    predicted[:3, 3] = T1[:3, 3] + s * (T1[:3, 3] - T0[:3, 3])
    turn, _ = cv2.Rodrigues(T0[:3, :3].T @ T1[:3, :3])
    step, _ = cv2.Rodrigues(turn * s)
    predicted[:3, :3] = T1[:3, :3] @ step
    return predicted


def agrees(world_from_camera: np.ndarray, stamp: float, history, config, predicted: np.ndarray | None = None) -> tuple[bool, str]:
    """Whether a pose at ``stamp`` agrees with the motion model of ``history`` (the last one or
    two poses, oldest first), and why not. ``config``: the profile's ``stream`` section.
    ``predicted``: the pose odometry predicts (else the constant-velocity one), held to the
    position tolerance as a known velocity is."""
    if not history:
        return False, "no motion model"
    last = history[-1]
    dt = max(stamp - last.stamp, MIN_DT_S)
    position = world_from_camera[:3, 3]
    moved = float(np.linalg.norm(position - last.world_from_camera[:3, 3]))
    if moved > config.max_speed * dt:
        return False, f"moved {moved:.2f} m in {dt:.3f} s (> stream.max_speed {config.max_speed:g} m/s)"
    measured_motion = predicted is not None
    predicted = predict(history, stamp) if predicted is None else predicted
    turned = rotation_angle_deg(predicted[:3, :3], world_from_camera[:3, :3])
    allowed = config.max_angular_speed * dt + ROTATION_SLACK_DEG
    if turned > allowed:
        return False, f"{turned:.1f} deg off the predicted rotation (> {allowed:.1f}: stream.max_angular_speed)"
    if len(history) >= 2 or measured_motion:
        off = float(np.linalg.norm(position - predicted[:3, 3]))
        tolerance = config.max_deviation_m + 0.5 * config.max_acceleration * dt * dt
        if off > tolerance:
            return False, f"{off:.2f} m off the predicted position (> {tolerance:.2f} m: stream.max_deviation_m, max_acceleration)"
    return True, ""


class MotionModel:
    """The last two consistent poses: the constant-velocity prediction and the consistency test."""

    def __init__(self):
        self.history: deque[StampedPose] = deque(maxlen=2)

    def __bool__(self) -> bool:
        return bool(self.history)

    def clear(self) -> None:
        self.history.clear()

    def add(self, pose: StampedPose) -> None:
        self.history.append(pose)

    def predict(self, stamp: float) -> np.ndarray | None:
        return predict(self.history, stamp) if self.history else None

    def agrees(self, world_from_camera, stamp: float, config, predicted=None) -> tuple[bool, str]:
        return agrees(world_from_camera, stamp, self.history, config, predicted)


@dataclass
class ChainEvidence:
    """What a relocalized pose of a chain brings besides agreeing with its neighbours (issue 28):
    its inlier count and inlier 3D points."""

    inliers: int
    points: np.ndarray
    needed: int = 0  # the inliers this pose needs (the tracker's bar for its frame); 0: stream.min_inliers

    @classmethod
    def of(cls, result, needed: int = 0) -> "ChainEvidence":
        ids = getattr(result, "inlier_point_ids", None)
        return cls(int(result.num_inliers), np.unique(np.asarray(ids if ids is not None else [], np.int64)), int(needed))


#: the share of the smaller inlier set two successive poses of a chain must have in common: the
#: same camera a fraction of a second apart sees the same points; two wrong poses rarely do
CHAIN_MIN_SHARED = 0.2


def chain_confirms(evidence: list[ChainEvidence], config) -> bool:
    """Whether ``stream.confirm`` poses that agree with each other also carry what a chain of wrong
    relocalizations cannot easily give (issue 28: two wrong poses, 0.88 m off with 23 inliers,
    agreed and were published ``consistent``): each with at least ``stream.min_inliers`` inliers
    (as many as a pose must have to be tracked from; its ``needed`` where the tracker set one), and each sharing at least
    :data:`CHAIN_MIN_SHARED` of its inlier points with the pose before it (the same place seen)."""
    if any(e.inliers < (e.needed or config.min_inliers) for e in evidence):
        return False
    for previous, current in zip(evidence, evidence[1:]):
        smaller = min(len(previous.points), len(current.points))
        if smaller == 0 or len(np.intersect1d(previous.points, current.points, assume_unique=True)) < CHAIN_MIN_SHARED * smaller:
            return False
    return True
