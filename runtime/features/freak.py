"""FREAK descriptors (Alahi et al. 2012) for the map's ``points_freak``, which the Direct+FREAK
baseline matches against: one width, one way to compute them, one way to pick a point's."""

from __future__ import annotations

import cv2
import numpy as np

FREAK_BYTES = 64  # OpenCV's FREAK: 512 bits


def create_freak():
    return cv2.xfeatures2d.FREAK_create()


def compute_freak(freak, image: np.ndarray, keypoints_xy: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FREAK at hierloc-pixel keypoints: (descriptors uint8 Nx64, valid bool N)."""
    cv_keypoints = [
        cv2.KeyPoint(float(x) - 0.5, float(y) - 0.5, float(s), -1, 0, 0, i) for i, ((x, y), s) in enumerate(zip(keypoints_xy, sizes))
    ]
    descriptors = np.zeros((len(cv_keypoints), FREAK_BYTES), dtype=np.uint8)
    valid = np.zeros(len(cv_keypoints), dtype=bool)
    if not cv_keypoints:
        return descriptors, valid
    kept, computed = freak.compute(image, cv_keypoints)
    if computed is not None and len(kept):
        ids = np.array([k.class_id for k in kept], dtype=np.int64)
        descriptors[ids] = computed
        valid[ids] = True
    return descriptors, valid


def best_freak_observation(obs_point: np.ndarray, ranks: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the best-ranked observation (medoid first) that has a FREAK descriptor.

    FREAK cannot describe keypoints whose sampling pattern leaves the image, so the medoid's own
    keypoint may have none. Returns ``(first, has)``: ``first[p]`` the chosen observation of
    point ``p`` (points in increasing order, every point observed at least once), ``has[p]``
    whether it has a valid FREAK at all (a point without one is dropped by the callers).
    """
    order = np.lexsort((ranks, ~valid, obs_point))  # by (point, not valid, rank)
    first = order[np.concatenate([[True], obs_point[order][1:] != obs_point[order][:-1]])] if len(order) else order
    return first, valid[first]
