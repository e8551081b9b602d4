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
"""

from __future__ import annotations

import numpy as np

from .match_index import _nearest_words, _word_search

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
        self.descriptors = np.ascontiguousarray(np.asarray(map.points_descriptor)[order], dtype=np.float32)
        self._column_min = np.empty(len(self.descriptors), np.float32)  # the kernel's scratch: once, not per frame
        self.obs_indptr = np.asarray(map.point_obs_indptr, dtype=np.int64)
        self.obs_keyframe = np.asarray(map.point_obs_keyframe, dtype=np.int64)
        # a keyframe's votes divided by (its points) ** normalise: a keyframe that sees many points
        # collects chance votes in proportion
        points_per_keyframe = np.maximum(np.diff(np.asarray(map.keyframe_obs_indptr)), 1).astype(np.float64)
        self.keyframe_weight = points_per_keyframe ** -float(normalise)

    def matched_points(self, descriptors: np.ndarray) -> np.ndarray:
        """The map point matched by each query keypoint that passes the ratio test among the
        points of its ``words_per_keypoint`` nearest words (int64)."""
        query = np.ascontiguousarray(descriptors, dtype=np.float32)
        if len(query) == 0 or len(self.descriptors) == 0:
            return np.zeros(0, np.int64)
        query_words = np.empty((len(query), self.words_per_keypoint), np.int32)
        _nearest_words(query @ self.words.T, self.word_sqnorm, self.words_per_keypoint, query_words)
        best1 = np.empty(len(query), np.float32)
        best2 = np.empty(len(query), np.float32)
        index1 = np.empty(len(query), np.int32)
        _word_search(query, query_words, self.descriptors, self.word_start, best1, best2, index1, self._column_min)
        keep = (index1 >= 0) & (best1 < self.ratio_sq * best2)
        return self.point_of_row[index1[keep]]

    def scores(self, descriptors: np.ndarray) -> np.ndarray:
        """Votes per keyframe (float64, K), normalised by its number of points."""
        points = self.matched_points(descriptors)
        starts, ends = self.obs_indptr[points], self.obs_indptr[points + 1]
        lengths = ends - starts
        if lengths.sum() == 0:
            return np.zeros(self.num_keyframes)
        offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        keyframes = self.obs_keyframe[np.arange(lengths.sum()) + offsets]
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
