"""A prior that needs no network: the frame's own local features vote for keyframes (issue 32),
fused with the network's ranking.

* **votes** (:class:`KeyframeVotes`): each query keypoint goes to its nearest word of the map's
  matching vocabulary (``match_words``, :mod:`hierloc.localize.match_index`) and is compared with the
  points of that word only (one small BLAS product a word, the map's points sorted by word once);
  a keypoint whose nearest point passes the ratio test votes for every keyframe that observes the
  point. It approximates matching every keypoint against the whole map (the issue's brute-force
  voting) at ~1/W of its cost, a few ms a frame.
* **fusion** (:func:`fuse_rankings`): reciprocal rank fusion (Cormack et al., SIGIR 2009) of the
  network's top candidates and the voted ranking: ``(1 - w) / (k + rank_network) + w / (k +
  rank_votes)`` (ranks from 1; a frame absent from a list gets nothing from it). Ranks, not
  scores: the network's cosine and a vote count share no scale.
* **geometric re-ranking** (:class:`GeometricRerank`, ``retrieval.rerank``): the keypoints matched
  the same way to the points the candidate keyframes observe (those alone: the cost is bounded by
  the candidates, not the map) give 2D-3D correspondences; ``pose``:
  one P3P RANSAC on those of all candidates, and the candidates ordered by the verified pose as the
  oracle orders keyframes (facing within 60 degrees by camera-centre distance,
  :func:`hierloc.geometry.rank_views_by_pose`); ``inliers``: one RANSAC a candidate, ordered by its
  inliers (ties: the network's order). No verified pose (too few inliers): the network's order.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import invert_pose, pose_matrix, rank_views_by_pose
from ..numba_setup import njit
from .match_index import WordSearch, _nearest_words

#: the nearest words a keypoint is compared in (soft assignment: a match near a word's border is kept)
WORDS_PER_KEYPOINT = 2
#: a keyframe's votes over (its points) ** NORMALISE
NORMALISE = 0.0
#: reciprocal rank fusion's constant: small, so the first ranks of each list dominate
RRF_K = 10.0


def fuse_rankings(network: np.ndarray, votes: np.ndarray, weight: float, num: int, k: float = RRF_K) -> np.ndarray:
    """The ``num`` best frames of two rankings (int arrays, best first) by reciprocal rank
    fusion, ``weight`` the votes' share (0: the network's order, 1: the votes' order); ties
    keep the network's order, then the votes'. int32."""
    network = np.asarray(network, dtype=np.int64).reshape(-1)
    votes = np.asarray(votes, dtype=np.int64).reshape(-1)
    frames = np.concatenate([network, votes[~np.isin(votes, network)]])
    if len(frames) == 0:
        return np.zeros(0, np.int32)
    score = np.zeros(len(frames))
    position = {int(f): i for i, f in enumerate(frames)}
    for rank, frame in enumerate(network):
        score[position[int(frame)]] += (1.0 - weight) / (k + rank + 1)
    for rank, frame in enumerate(votes):
        score[position[int(frame)]] += weight / (k + rank + 1)
    order = np.argsort(-score, kind="stable")  # stable: the concatenation's order breaks ties
    return frames[order][: int(num)].astype(np.int32)


class KeyframeVotes:
    """``scores(descriptors)``: per keyframe, the query keypoints whose nearest point (among the
    points of the keypoint's word, ratio test ``ratio``) it observes; ``rank(descriptors, num)``:
    the keyframes with votes, most first. Needs the map's ``match_words`` and ``points_word``."""

    def __init__(self, map, ratio: float = 0.8, words_per_keypoint: int = WORDS_PER_KEYPOINT, normalise: float = NORMALISE):
        if not (map.has("match_words") and map.has("points_word")):
            raise ValueError("the map has no matching vocabulary (match_words): rebuild it with hierloc map build")
        self.num_keyframes = int(map.num_keyframes)
        self.ratio_sq = float(ratio) ** 2
        self.words = np.ascontiguousarray(map.match_words, dtype=np.float32)
        self.word_sqnorm = np.einsum("ij,ij->i", self.words, self.words).astype(np.float32)
        self.words_per_keypoint = int(max(1, min(int(words_per_keypoint), len(self.words))))
        points_word = np.asarray(map.points_word, dtype=np.int64)
        order = np.argsort(points_word, kind="stable")
        self.word_start = np.searchsorted(points_word[order], np.arange(len(self.words) + 1)).astype(np.int64)
        self.point_of_row = order  # the map point of each row of the word-sorted descriptors
        self.row_of_point = np.empty_like(order)
        self.row_of_point[order] = np.arange(len(order))
        self.row_word = points_word[order]  # ascending
        # as stored (uint8 for SIFT), word by word: a float32 copy of a 10,000-keyframe map's million
        # points held 512 MB; the candidates' rows are gathered and widened per frame instead (below)
        self.stored = np.ascontiguousarray(np.asarray(map.points_descriptor)[order])
        self._everything: np.ndarray | None = None  # float32 of every row: made once, for a search of the whole map
        self._gathered = np.empty((0, self.stored.shape[1]), self.stored.dtype)  # the candidates' rows: grown, kept
        self._widened = np.empty((0, self.stored.shape[1]), np.float32)
        self._column_min = np.empty(len(self.stored), np.float32)  # the kernel's scratch: once, not per frame
        self._search = WordSearch(len(self.words))  # its scratch grown to the first frame's keypoints
        self.obs_indptr = np.asarray(map.point_obs_indptr, dtype=np.int64)
        self.obs_keyframe = np.asarray(map.point_obs_keyframe, dtype=np.int64)
        # a keyframe's votes divided by (its points) ** normalise: a keyframe that sees many points
        # collects chance votes in proportion
        points_per_keyframe = np.maximum(np.diff(np.asarray(map.keyframe_obs_indptr)), 1).astype(np.float64)
        self.keyframe_weight = points_per_keyframe ** -float(normalise)

    def matched_points(self, descriptors: np.ndarray) -> np.ndarray:
        """The map point matched by each query keypoint that passes the ratio test among the
        points of its ``words_per_keypoint`` nearest words (int64)."""
        return self.matches(descriptors)[1]

    def shares_words(self, word_index) -> bool:
        """Whether ``word_index`` (the place matching's :class:`~hierloc.localize.match_index.WordIndex`)
        assigns this vocabulary's words, at least ``words_per_keypoint`` of them nearest first."""
        words = getattr(word_index, "words", None)
        return (
            words is not None
            and words.shape == self.words.shape
            and word_index.words_per_query >= self.words_per_keypoint
            and np.array_equal(words, self.words)
        )

    def matches(self, descriptors: np.ndarray, among: np.ndarray | None = None, word_index=None) -> tuple[np.ndarray, np.ndarray]:
        """``(keypoints, points)`` (int64, parallel): each query keypoint that passes the ratio test
        among the points of its ``words_per_keypoint`` nearest words, and its nearest point;
        ``among`` (map point indices): only those points are compared (the rest of the map unread).
        ``word_index`` (one :meth:`shares_words` accepted): the query's words come from its
        ``assign``, which keeps them for the place matching of the same frame (one product of the
        keypoints with the vocabulary a frame, not two)."""
        query = np.ascontiguousarray(descriptors, dtype=np.float32)
        rows, word_start = None, self.word_start
        if among is not None:
            rows = np.sort(self.row_of_point[np.asarray(among, dtype=np.int64)])  # still word by word
            word_start = np.searchsorted(self.row_word[rows], np.arange(len(self.words) + 1)).astype(np.int64)
        points = self._every_row() if rows is None else self._rows(rows)
        if len(query) == 0 or len(points) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        if word_index is not None and len(query) <= len(word_index.query_words):
            query_words = np.ascontiguousarray(word_index.assign(query)[:, : self.words_per_keypoint])
        else:
            query_words = np.empty((len(query), self.words_per_keypoint), np.int32)
            _nearest_words(query @ self.words.T, self.word_sqnorm, self.words_per_keypoint, query_words)
        best1 = np.empty(len(query), np.float32)
        best2 = np.empty(len(query), np.float32)
        index1 = np.empty(len(query), np.int32)
        self._search(query, query_words, points, word_start, best1, best2, index1, self._column_min[: len(points)])
        keep = (index1 >= 0) & (best1 < self.ratio_sq * best2)
        matched = index1[keep] if rows is None else rows[index1[keep]]
        return np.flatnonzero(keep).astype(np.int64), self.point_of_row[matched]

    def _rows(self, rows: np.ndarray) -> np.ndarray:
        """The descriptors of ``rows`` for the word search (a view of a buffer kept for the next frame),
        gathered as stored: uint8 rows go to the kernel as they are, which widens each value as it reads
        it (the corridor's 39k candidate points: 2.5 ms gathered as float32, 1.3 gathered as uint8 and
        widened into a second buffer, re-rank 5.1 -> 4.0 ms without that buffer); other dtypes (float16)
        are widened to float32 here (exact either way)."""
        count = len(rows)
        if len(self._gathered) < count:
            self._gathered = np.empty((max(count, 2 * len(self._gathered)), self.stored.shape[1]), self.stored.dtype)
        gathered = self._gathered[:count]
        np.take(self.stored, rows, axis=0, out=gathered, mode="clip")
        if gathered.dtype == np.uint8:
            return gathered
        if len(self._widened) < count:
            self._widened = np.empty((len(self._gathered), self.stored.shape[1]), np.float32)
        widened = self._widened[:count]
        widened[...] = gathered
        return widened

    def _every_row(self) -> np.ndarray:
        if self._everything is None:  # the whole-map search (votes): every row widened once
            self._everything = np.ascontiguousarray(self.stored, dtype=np.float32)
        return self._everything

    def observers(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, keyframes)``: for each observation of ``points[row]``, the row and its keyframe."""
        starts = self.obs_indptr[points]
        lengths = self.obs_indptr[points + 1] - starts
        total = int(lengths.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        return np.repeat(np.arange(len(points)), lengths), self.obs_keyframe[np.arange(total) + offsets]

    def scores(self, descriptors: np.ndarray) -> np.ndarray:
        """Votes per keyframe (float64, K), normalised by its number of points."""
        _, keyframes = self.observers(self.matched_points(descriptors))
        if len(keyframes) == 0:
            return np.zeros(self.num_keyframes)
        return np.bincount(keyframes, minlength=self.num_keyframes).astype(np.float64) * self.keyframe_weight

    def rank(self, descriptors: np.ndarray, num: int) -> np.ndarray:
        """The ``num`` keyframes with the most votes (none without votes), most first; int32."""
        score = self.scores(descriptors)
        order = np.argsort(-score, kind="stable")[: int(num)]
        return order[score[order] > 0].astype(np.int32)


class VoteFusion:
    """The profile's ``retrieval.fusion: votes``: the network's candidates reordered with the
    frame's votes (``fuse(candidates, descriptors, num)``)."""

    def __init__(self, map, weight: float, candidates: int, ratio: float = 0.8):
        self.votes = KeyframeVotes(map, ratio)
        self.weight = float(weight)
        self.candidates = int(candidates)

    def fuse(self, network: np.ndarray, descriptors: np.ndarray, num: int) -> np.ndarray:
        voted = self.votes.rank(descriptors, self.candidates)
        return fuse_rankings(network, voted, self.weight, num)

    def reorder(self, network: np.ndarray, features, num: int) -> np.ndarray:
        """:class:`hierloc.localize.priors.PriorStage`'s call: :meth:`fuse` on the frame's descriptors."""
        return self.fuse(network, features.descriptors, num)


#: a candidate needs this many correspondences for its own RANSAC (mode ``inliers``): P3P's 4, and some
MIN_CANDIDATE_MATCHES = 6
#: RANSAC's confidence (OpenCV asserts 0 < c < 1): a ranking, not the frame's pose, so it stops early
RERANK_CONFIDENCE = 0.99


@njit(cache=True, nogil=True)
def _first_marks(points, marks, out) -> int:
    """``points`` without repeats into ``out`` (first occurrences, in order); ``marks`` (all False) is
    set at them and cleared again: the work is ``points``', not the map's. Returns the count."""
    count = 0
    for p in points:
        if not marks[p]:
            marks[p] = True
            out[count] = p
            count += 1
    for i in range(count):
        marks[out[i]] = False
    return count


class GeometricRerank:
    """The profile's ``retrieval.rerank`` (``pose`` or ``inliers``): the network's ``candidates``
    best reordered by the geometry of the frame's matches to their points
    (``reorder(network, features, num)``; the rest of ``network`` follows unchanged).
    ``last``: what the last frame did (``matches``, ``inliers``, ``verified``). Every keypoint is
    matched: every 2nd / 4th of tum_rpy_split's (600 / 300 of ~1,300) kept the prior frames' place
    recall@10 at 0.89 / 0.87 instead of 0.93."""

    def __init__(
        self, map, mode: str, candidates: int, ratio: float, iterations: int, threshold_px: float, min_inliers: int, word_index=None
    ):
        if mode not in ("pose", "inliers"):
            raise ValueError(f"retrieval.rerank {mode!r}: use none, pose or inliers")
        self.votes = KeyframeVotes(map, ratio)
        # the place matching's vocabulary index, when it is this one: the frame's words assigned once
        self.word_index = word_index if word_index is not None and self.votes.shares_words(word_index) else None
        self.mode = mode
        self.candidates = int(candidates)
        self.iterations = int(iterations)
        self.threshold_px = float(threshold_px)
        self.min_inliers = int(min_inliers)
        self.points_xyz = np.asarray(map.points_xyz, dtype=np.float64)
        self.keyframe_poses = np.asarray(map.keyframe_world_from_camera, dtype=np.float64)
        self._rank = np.full(self.votes.num_keyframes, -1, np.int64)  # keyframe -> its place among the candidates
        self.keyframe_indptr = np.asarray(map.keyframe_obs_indptr, dtype=np.int64)
        self.keyframe_point = np.asarray(map.keyframe_obs_point, dtype=np.int64)
        self._among = np.zeros(len(self.points_xyz), np.bool_)  # the candidates' points, marked per frame
        _first_marks(np.zeros(0, np.int64), self._among, np.zeros(0, np.int64))  # compiled (or loaded) now, not on a frame
        self.last: dict = {}

    def correspondences(self, top: np.ndarray, features) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(keypoints, points, rows, candidate)``: the vocabulary matches (parallel keypoint and map
        point indices) and, per observation of a matched point by a candidate, the match's row and
        the candidate's index in ``top``, sorted by candidate."""
        keypoints, points = self.votes.matches(features.descriptors, self._candidate_points(top), self.word_index)  # theirs only
        rows, keyframes = self.votes.observers(points)
        self._rank[top] = np.arange(len(top))
        candidate = self._rank[keyframes]
        self._rank[top] = -1
        keep = candidate >= 0
        rows, candidate = rows[keep], candidate[keep]
        order = np.argsort(candidate, kind="stable")
        return keypoints, points, rows[order], candidate[order]

    def _candidate_points(self, top: np.ndarray) -> np.ndarray:
        """The points the candidate keyframes observe, each once, in the order first seen (the search
        sorts them by word), by marking: their lists overlap, and a sort of all of them cost more. The
        marks are read back at the points marked, not over the map (at 100,000 keyframes, 10 million
        points, a scan of every mark took ~2 ms a frame)."""
        seen = [self.keyframe_point[self.keyframe_indptr[k] : self.keyframe_indptr[k + 1]] for k in top]
        if not seen:
            return np.zeros(0, np.int64)
        candidates = np.concatenate(seen)  # int64, as keyframe_point
        among = np.empty(len(candidates), np.int64)
        return among[: _first_marks(candidates, self._among, among)]

    def inliers_among(self, top: np.ndarray, verified: dict, camera) -> int:
        """Of a verified pose's matches (``last`` of a frame, with its pose), the inliers whose point a keyframe
        of ``top`` observes: about what a re-rank of ``top`` alone would have verified (its search limited to
        their points; ``retrieval.cascade``'s estimate on a frame that did not try its first pass)."""
        seen = [self.keyframe_point[self.keyframe_indptr[k] : self.keyframe_indptr[k + 1]] for k in np.asarray(top, np.int64)]
        ids = np.asarray(verified.get("point_ids", ()), np.int64)
        if not seen or len(ids) == 0:
            return 0
        camera_from_world = invert_pose(np.asarray(verified["world_from_camera"], np.float64))
        rvec = cv2.Rodrigues(np.ascontiguousarray(camera_from_world[:3, :3]))[0]
        projected = cv2.projectPoints(
            np.asarray(verified["points_3d"], np.float64), rvec, camera_from_world[:3, 3].copy(), camera.K, camera.distortion
        )[0]
        inlier = np.linalg.norm(projected.reshape(-1, 2) - np.asarray(verified["points_2d"], np.float64), axis=1) < self.threshold_px
        observed = np.concatenate(seen)
        self._among[observed] = True
        count = int(self._among[ids[inlier]].sum())
        self._among[observed] = False  # all False again, as _candidate_points expects
        return count

    def _ransac(self, points_3d, points_2d, camera) -> tuple[np.ndarray | None, int]:
        """``(world_from_camera or None, inliers)`` of one P3P RANSAC."""
        if len(points_3d) < 4:
            return None, 0
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                points_3d,
                points_2d,
                camera.K,
                camera.distortion,
                iterationsCount=self.iterations,
                reprojectionError=self.threshold_px,
                confidence=RERANK_CONFIDENCE,
                flags=cv2.SOLVEPNP_P3P,
            )
        except cv2.error:
            return None, 0
        if not ok or inliers is None:
            return None, 0
        camera_from_world = pose_matrix(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
        return invert_pose(camera_from_world), len(inliers)

    def reorder(self, network: np.ndarray, features, num: int) -> np.ndarray:
        """The first ``num`` of ``network`` (int, best first) with its ``candidates`` best reordered
        (int32); no keypoints or no candidates: the network's order."""
        network = np.asarray(network, dtype=np.int64).reshape(-1)
        top, rest = network[: self.candidates], network[self.candidates :]
        self.last = {"matches": 0, "inliers": 0, "verified": False}
        if len(top) == 0 or features is None or len(features) == 0:
            return network[: int(num)].astype(np.int32)
        if self.mode == "pose":
            # every point matched is one a candidate observes (the search was limited to those), so the
            # pose takes every match: no observers, no sort by candidate (issue 32: the same RANSAC input)
            keypoints, points = self.votes.matches(features.descriptors, self._candidate_points(top), self.word_index)
            points_2d, points_3d = np.asarray(features.keypoints, dtype=np.float64)[keypoints], self.points_xyz[points]
            order = self._by_pose(top, points_2d, points_3d, features.camera)
            if self.last["verified"]:  # the frame's pose may come from these (localizer.rerank_pose_min_inliers)
                # ... and the order it was given: the localizer's search falls back to it (localizer.rerank_fallback)
                self.last.update(points_2d=points_2d, points_3d=points_3d, point_ids=points, given=network[: int(num)].astype(np.int32))
        else:
            keypoints, points, rows, candidate = self.correspondences(top, features)
            points_2d = np.asarray(features.keypoints, dtype=np.float64)[keypoints]
            order = self._by_inliers(len(top), rows, candidate, points_2d, self.points_xyz[points], features.camera)
        return np.concatenate([top[order], rest])[: int(num)].astype(np.int32)

    def _by_pose(self, top, points_2d, points_3d, camera) -> np.ndarray:
        """The candidates as seen from the pose of all their correspondences."""
        pose, inliers = self._ransac(points_3d, points_2d, camera)
        verified = pose is not None and inliers >= self.min_inliers
        self.last = {"matches": int(len(points_3d)), "inliers": int(inliers), "verified": bool(verified)}
        if not verified:
            return np.arange(len(top))
        self.last["world_from_camera"] = pose
        return rank_views_by_pose(self.keyframe_poses[top], pose)

    def _by_inliers(self, count, rows, candidate, points_2d, points_3d, camera) -> np.ndarray:
        """The candidates by the inliers of each one's own RANSAC (ties: the network's order)."""
        score = np.zeros(count, np.int64)
        bounds = np.searchsorted(candidate, np.arange(count + 1))
        for c in range(count):
            mine = rows[bounds[c] : bounds[c + 1]]
            if len(mine) >= MIN_CANDIDATE_MATCHES:
                _, score[c] = self._ransac(points_3d[mine], points_2d[mine], camera)
        score[score < self.min_inliers] = 0  # unverified: behind every verified one, in the network's order
        self.last = {"matches": int(len(np.unique(rows))), "inliers": int(score.max(initial=0)), "verified": bool(score.any())}
        return np.argsort(-score, kind="stable")
