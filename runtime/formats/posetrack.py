"""Stamped poses interpolated at a stamp (:class:`PoseTrack`: linear in translation, slerp in rotation,
only between two samples close enough), shared by the ROS bag reader and the trajectory files."""

from __future__ import annotations

import numpy as np

from ..geometry import pose_matrix, qvec_to_rotmat

DEFAULT_MAX_POSE_GAP_S = 0.2


# --- poses ---------------------------------------------------------------------------------------
def _slerp(q0: np.ndarray, q1: np.ndarray, weight: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (any order of components), the short way round."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: linear, normalised (slerp's formula divides by ~0)
        q = q0 + weight * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - weight) * theta) * q0 + np.sin(weight * theta) * q1) / np.sin(theta)


class PoseTrack:
    """Samples of one moving transform (stamps in ns; translation; quaternion x, y, z, w as ROS),
    interpolated at a stamp only between two samples at most ``max_gap`` seconds apart."""

    def __init__(self):
        self._stamps: list[int] = []
        self._values: list[np.ndarray] = []  # 7: tx ty tz qx qy qz qw
        self._arrays = None

    def add(self, stamp: int, translation, quaternion_xyzw) -> None:
        q = np.asarray(quaternion_xyzw, dtype=np.float64)
        norm = np.linalg.norm(q)
        if not np.isfinite(norm) or norm < 1e-9 or not np.all(np.isfinite(translation)):
            return
        self._stamps.append(int(stamp))
        self._values.append(np.concatenate([np.asarray(translation, dtype=np.float64), q / norm]))
        self._arrays = None

    def __len__(self) -> int:
        return len(self._stamps)

    def _sorted(self):
        if self._arrays is None:
            stamps = np.asarray(self._stamps, dtype=np.int64)
            order = np.argsort(stamps, kind="stable")  # tf may arrive out of order: several publishers
            self._arrays = (stamps[order], np.asarray(self._values).reshape(-1, 7)[order])
        return self._arrays

    def span(self) -> tuple[float, float]:
        stamps, _ = self._sorted()
        return stamps[0] / 1e9, stamps[-1] / 1e9

    def at(self, stamp: int, max_gap_s: float) -> tuple[np.ndarray | None, str]:
        """(4x4 transform, "") or (None, why not)."""
        stamps, values = self._sorted()
        if not len(stamps):
            return None, "no samples"
        right = int(np.searchsorted(stamps, stamp, side="left"))
        if right < len(stamps) and stamps[right] == stamp:
            return _matrix(values[right]), ""
        if right == 0 or right == len(stamps):
            side = "before the first" if right == 0 else "after the last"
            return None, f"{side} pose ({stamps[0] / 1e9:.3f}-{stamps[-1] / 1e9:.3f} s)"
        t0, t1 = stamps[right - 1], stamps[right]
        gap = (t1 - t0) / 1e9
        if gap > max_gap_s:
            return None, f"poses {gap:.3f} s apart around it (more than --max-pose-gap {max_gap_s:g} s)"
        weight = (stamp - t0) / (t1 - t0)
        v0, v1 = values[right - 1], values[right]
        translation = (1 - weight) * v0[:3] + weight * v1[:3]
        return _matrix(np.concatenate([translation, _slerp(v0[3:], v1[3:], weight)])), ""


def _matrix(value: np.ndarray) -> np.ndarray:
    qx, qy, qz, qw = value[3:]
    return pose_matrix(qvec_to_rotmat([qw, qx, qy, qz]), value[:3])


#: the longest gap poses are interpolated across: beyond a minute an interpolation is a guess
MAX_POSE_GAP_S = 60.0
