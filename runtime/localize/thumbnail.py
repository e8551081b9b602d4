"""The thumbnail global descriptor and its fusion with the network's (issue 32).

The thumbnail is a patch-normalised 32x24 grayscale image (12 patches of 8x8, each to zero mean and
unit deviation, the whole L2-normalised: 768 values, ~0.1 ms a frame). Across seasons it is the better
prior (Nordland winter vs summer, whitened on the summer database: R@5 51 % against the student's
15 %), indoors the network is (tum_rpy_split place recall@10 0.79 against 0.75): each is good where the
other is weak. A map stores both (``keyframe_thumbnail`` and its own PCA, fitted on the map's keyframes
with the same ``retrieval.pca_dim`` / ``whitening`` as the network's), and the query's similarity to a
keyframe is the weighted sum of the two cosines::

    s = (1 - w) * cos(student_q, student_k) + w * cos(thumbnail_q, thumbnail_k),  w = retrieval.thumbnail_weight

Both cosines are inner products of PCA'd, L2-normalised vectors, so the fused search is one inner
product over the two concatenated, the keyframes' parts scaled by their weights
(:func:`fused_database`, :func:`fused_query`); the concatenation puts the leading PCA dims of both first,
so the two-stage search's coarse shortlist sees both descriptors. A map without the thumbnail arrays
(built before them) falls back to the network alone, and says so (``RetrievalPrior.fusion``).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..map.schema import THUMBNAIL_ARRAYS  # noqa: F401 (the map's arrays of this descriptor, re-exported)

THUMBNAIL_SIZE = (32, 24)  # width, height
THUMBNAIL_PATCH = 8
THUMBNAIL_DIM = THUMBNAIL_SIZE[0] * THUMBNAIL_SIZE[1]
THUMBNAIL_KIND = "patch-normalised 32x24 grayscale thumbnail, 8x8 patches, INTER_AREA"


def thumbnail_descriptor(gray: np.ndarray) -> np.ndarray:
    """The 768-float thumbnail descriptor of a grayscale uint8 image (L2-normalised)."""
    if gray.ndim != 2 or gray.size == 0:
        raise ValueError(f"thumbnail: expected a non-empty grayscale image, got shape {gray.shape}")
    width, height = THUMBNAIL_SIZE
    small = cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
    rows, cols = height // THUMBNAIL_PATCH, width // THUMBNAIL_PATCH
    patches = small.reshape(rows, THUMBNAIL_PATCH, cols, THUMBNAIL_PATCH).transpose(0, 2, 1, 3).reshape(rows * cols, -1)
    patches = (patches - patches.mean(axis=1, keepdims=True)) / (patches.std(axis=1, keepdims=True) + 1e-3)
    flat = patches.reshape(-1)
    return flat / (np.linalg.norm(flat) + 1e-12)


def fused_scores(student_db: np.ndarray, student_q: np.ndarray, thumb_db: np.ndarray, thumb_q: np.ndarray, weight: float) -> np.ndarray:
    """The fused similarity of every database row to every query row: (1 - w) cos_student + w cos_thumbnail
    (all inputs PCA'd and L2-normalised; Q x K)."""
    student = np.atleast_2d(student_q) @ np.atleast_2d(student_db).T
    thumb = np.atleast_2d(thumb_q) @ np.atleast_2d(thumb_db).T
    return ((1.0 - weight) * student + weight * thumb).astype(np.float32)


def _split(dim_a: int, dim_b: int, coarse_dim: int) -> tuple[int, int]:
    """How many leading dims of each part go into the coarse prefix (half each, where they have them)."""
    lead_a = min(dim_a, max(coarse_dim - min(dim_b, coarse_dim // 2), 0))
    return lead_a, min(dim_b, coarse_dim - lead_a)


def fused_database(student: np.ndarray, thumb: np.ndarray, weight: float, coarse_dim: int) -> np.ndarray:
    """K x (d + t): the keyframes' two PCA'd descriptors, scaled by 1 - w and w, the leading dims of
    both first (the two-stage search's coarse prefix); the query is :func:`fused_query`."""
    student, thumb = np.atleast_2d(student), np.atleast_2d(thumb)
    lead_s, lead_t = _split(student.shape[1], thumb.shape[1], coarse_dim)
    student, thumb = student * (1.0 - weight), thumb * weight
    parts = [student[:, :lead_s], thumb[:, :lead_t], student[:, lead_s:], thumb[:, lead_t:]]
    return np.ascontiguousarray(np.concatenate(parts, axis=1), dtype=np.float32)


def fused_query(student: np.ndarray, thumb: np.ndarray, coarse_dim: int, out: np.ndarray | None = None) -> np.ndarray:
    """The query's two PCA'd descriptors in :func:`fused_database`'s order (unscaled: the weights are the database's)."""
    lead_s, lead_t = _split(len(student), len(thumb), coarse_dim)
    out = np.empty(len(student) + len(thumb), np.float32) if out is None else out
    out[:lead_s] = student[:lead_s]
    out[lead_s : lead_s + lead_t] = thumb[:lead_t]
    out[lead_s + lead_t : len(student) + lead_t] = student[lead_s:]
    out[len(student) + lead_t :] = thumb[lead_t:]
    return out
