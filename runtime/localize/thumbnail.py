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
(built before them) falls back to the network alone, and says so (``RetrievalPrior.similarity``).

No fixed w is good both indoors and across seasons, so ``retrieval.thumbnail_fusion: adaptive`` weighs
the two per query (query-adaptive late fusion, Zheng et al., CVPR 2015: a source that recognises the
place has an L-shaped sorted curve, a few high scores and then a drop; a confused one a flat curve).
Each source's cosines to the K keyframes are standardised, ``z_k = (cos_k - mean) / deviation`` over
all K (exact in the two-stage search too: from the database's moments), and its confidence is how far
its best stands out, ``max_k z_k``, over how far it stands out on the map's own keyframes (its
reference, :func:`source_reference`: the median over 200 keyframes of each one's best z against the
others; a source whose keyframes all look alike to it, as the thumbnail's do in a room filmed slowly,
needs a higher best to be trusted). With ``c = (max z / reference) ** p`` (``p =
retrieval.thumbnail_adaptive_power``), the fused score is::

    s_k = (c_network * z_network_k + c_thumbnail * z_thumbnail_k) / (c_network + c_thumbnail)

per query a weighted sum of the two cosines (plus a constant). It needs the two similarities apart
(:class:`AdaptiveIndex`: two inner products, O(K d), and two d x d quadratic forms for the deviations).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..map.schema import THUMBNAIL_ARRAYS  # noqa: F401 (the map's arrays of this descriptor, re-exported)
from .coarse import CoarseCodes

THUMBNAIL_SIZE = (32, 24)  # width, height
THUMBNAIL_PATCH = 8
THUMBNAIL_DIM = THUMBNAIL_SIZE[0] * THUMBNAIL_SIZE[1]
THUMBNAIL_KIND = "patch-normalised 32x24 grayscale thumbnail, 8x8 patches, INTER_AREA"


def area_thumbnail(gray: np.ndarray) -> np.ndarray:
    """``gray`` (uint8) shrunk to ``THUMBNAIL_SIZE`` as OpenCV's INTER_AREA does (float32 of its uint8
    result). Where the image is not a whole multiple of the thumbnail, OpenCV's fractional-area path took
    1.3 ms on a 1226 x 370 KITTI frame (its 640 x 480 frames: the whole-multiple path, 0.1 ms): there each
    cell's area is read off the image's integral at the cell's fractional corners (bilinear in the
    integral: exact for a piecewise-constant image), 0.3 ms, every pixel of 20 KITTI frames equal."""
    width, height = THUMBNAIL_SIZE
    rows, cols = gray.shape
    if (cols % width == 0 and rows % height == 0) or cols < width or rows < height:
        return cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
    integral = cv2.integral(gray, sdepth=cv2.CV_64F)  # (rows + 1) x (cols + 1)
    corners = []
    for count, size in ((height, rows), (width, cols)):
        at = np.arange(count + 1) * (size / count)
        low = np.minimum(np.floor(at).astype(np.int64), size - 1)
        corners.append((low, low + 1, at - low))
    (y0, y1, fy), (x0, x1, fx) = corners
    along_y = integral[y0] * (1.0 - fy)[:, None] + integral[y1] * fy[:, None]
    at = along_y[:, x0] * (1.0 - fx)[None] + along_y[:, x1] * fx[None]
    area = at[1:, 1:] - at[:-1, 1:] - at[1:, :-1] + at[:-1, :-1]
    return np.rint(area * (width * height / (rows * cols))).astype(np.float32)


def thumbnail_descriptor(gray: np.ndarray) -> np.ndarray:
    """The 768-float thumbnail descriptor of a grayscale uint8 image (L2-normalised)."""
    if gray.ndim != 2 or gray.size == 0:
        raise ValueError(f"thumbnail: expected a non-empty grayscale image, got shape {gray.shape}")
    width, height = THUMBNAIL_SIZE
    small = area_thumbnail(gray)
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


# Keyframes (evenly spaced) whose own curves against the map make a source's reference: the median
# of 200 is stable (Nordland's 1788: 4.32 / 4.31 against 4.32 / 4.21 from all) and costs 200 x K x d once.
REFERENCE_KEYFRAMES = 200


def standardised(scores: np.ndarray, mean: np.ndarray, deviation: np.ndarray) -> np.ndarray:
    """``(scores - mean) / deviation`` per query row (0 where a source's scores have no spread)."""
    safe = np.where(deviation > 1e-9, deviation, np.inf)
    return (np.atleast_2d(scores) - np.reshape(mean, (-1, 1))) / np.reshape(safe, (-1, 1))


def source_reference(database: np.ndarray, rows: int = REFERENCE_KEYFRAMES) -> float:
    """How far a source's best score stands out when it recognises a place of this map: the median over
    ``rows`` evenly spaced keyframes of the best z of each one's scores against the other keyframes
    (standardised over those). 1 where no keyframe's scores have a spread (fewer than 3 keyframes)."""
    database = np.asarray(database, np.float32)
    count = len(database)
    if count < 3:
        return 1.0
    picked = np.unique(np.linspace(0, count - 1, min(int(rows), count)).round().astype(np.int64))
    scores = (database[picked] @ database.T).astype(np.float64)
    rows_at = np.arange(len(picked))
    own = scores[rows_at, picked]
    mean = (scores.sum(axis=1) - own) / (count - 1)
    deviation = np.sqrt(np.maximum(((scores**2).sum(axis=1) - own**2) / (count - 1) - mean**2, 0.0))
    scores[rows_at, picked] = -np.inf
    spread = deviation > 1e-9
    best = (scores.max(axis=1)[spread] - mean[spread]) / deviation[spread]
    reference = float(np.median(best)) if len(best) else 0.0
    return reference if reference > 1e-9 else 1.0


def adaptive_weights(
    network_z: np.ndarray, thumb_z: np.ndarray, references=(1.0, 1.0), power: float = 4.0
) -> tuple[np.ndarray, np.ndarray]:
    """Each source's share per query row, from its standardised scores (Q x K' each, K' the keyframes
    scored, which must hold each source's best): its confidence, the best score's z (an L-shaped curve's
    is high, a flat one's low) over the source's reference (:func:`source_reference`: its best z on the
    map's own keyframes), raised to ``power``, over the two's sum; equal shares where neither stands
    out (a single keyframe, equal scores) or ``power`` is 0."""
    confidence = [
        (np.maximum(np.atleast_2d(z).max(axis=1, initial=0.0), 0.0) / float(reference)) ** float(power)
        for z, reference in zip((network_z, thumb_z), references)
    ]
    total = confidence[0] + confidence[1]
    usable = total > 1e-12
    share = np.where(usable, confidence[0] / np.where(usable, total, 1.0), 0.5)
    return share.astype(np.float32), (1.0 - share).astype(np.float32)


class AdaptiveIndex:
    """Top-N keyframes by the query-adaptive fusion (module doc) of the query's two PCA'd descriptors, as
    :class:`hierloc.localize.retrieval.GlobalIndex` searches one: exact up to ``exhaustive_max_keyframes``;
    above, each source's first ``coarse_dim`` dims shortlist its ``shortlist`` best, and both sources are
    scored on the union. Each source's mean and deviation over ALL keyframes come from its moments
    (the database's mean row and second-moment matrix: mean = q.m, var = q'Mq - mean^2, O(d^2) a query),
    so the two-stage search standardises exactly as the full pass does; each source's reference
    (:func:`source_reference`) is computed here, once.

    ``last_shares``: the network's and the thumbnail's share in the last query."""

    def __init__(self, network: np.ndarray, thumb: np.ndarray, config):
        self.databases = [np.ascontiguousarray(db, dtype=np.float32) for db in (network, thumb)]
        count = len(self.databases[0])
        if len(self.databases[1]) != count:
            raise ValueError(f"adaptive fusion: {count} network rows but {len(self.databases[1])} thumbnail rows")
        # float32 products (a 100k-keyframe map's two 512 x 512 take seconds in float64), kept in float64
        self.moments = [
            (db.sum(axis=0, dtype=np.float64) / max(count, 1), (db.T @ db).astype(np.float64) / max(count, 1)) for db in self.databases
        ]
        self.references = tuple(source_reference(db) for db in self.databases)
        self.power = float(config.thumbnail_adaptive_power)
        dims = min(db.shape[1] for db in self.databases)
        self.exhaustive = count <= config.exhaustive_max_keyframes or dims <= config.coarse_dim
        self.coarse_dim, self.shortlist = int(config.coarse_dim), int(config.shortlist)
        self.coarse = None if self.exhaustive else [CoarseCodes(db[:, : self.coarse_dim]) for db in self.databases]  # int8 (coarse.py)
        for codes in self.coarse or ():
            codes.warm_up()
        self._coarse_scores = np.empty(count if self.coarse else 0, np.float32)
        self.last_shares = (0.5, 0.5)

    def __len__(self) -> int:
        return len(self.databases[0])

    def _candidates(self, queries: list[np.ndarray], num: int) -> np.ndarray | None:
        """None (every keyframe) or the union of each source's coarse shortlist."""
        if self.exhaustive:
            return None
        keep = min(max(self.shortlist, num), len(self))
        picked = []
        for coarse, query in zip(self.coarse, queries):
            scores = coarse.scores(query, self._coarse_scores)
            picked.append(np.argpartition(np.negative(scores, out=scores), keep - 1)[:keep])
        return np.union1d(*picked)

    def search(self, network_query: np.ndarray, thumb_query: np.ndarray, num: int) -> np.ndarray:
        num = min(int(num), len(self))
        if num <= 0:
            return np.zeros(0, np.int32)
        queries = [np.ascontiguousarray(q, dtype=np.float32) for q in (network_query, thumb_query)]
        candidates = self._candidates(queries, num)
        standard = []
        for db, (mean_row, second), query in zip(self.databases, self.moments, queries):
            # numpy's own loop (einsum), not BLAS: one thread, as GlobalIndex (issue 29)
            scores = np.einsum("ij,j->i", db if candidates is None else db[candidates], query)
            q64 = query.astype(np.float64)
            mean = float(q64 @ mean_row)
            deviation = float(np.sqrt(max(float(np.einsum("i,i->", np.einsum("ij,j->i", second, q64), q64)) - mean * mean, 0.0)))
            standard.append(standardised(scores, np.array([mean]), np.array([deviation]))[0])
        share_n, share_t = adaptive_weights(standard[0][None], standard[1][None], self.references, self.power)
        self.last_shares = (float(share_n[0]), float(share_t[0]))
        fused = share_n[0] * standard[0] + share_t[0] * standard[1]
        top = np.argpartition(-fused, num - 1)[:num] if num < len(fused) else np.arange(len(fused))
        keys = candidates[top] if candidates is not None else top
        order = np.lexsort((keys, -fused[top]))  # best first; equal scores keep the lower keyframe index first
        return keys[order].astype(np.int32)
