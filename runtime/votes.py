"""A prior that needs no network: the frame's own local features vote for keyframes (issue 32),
fused with the network's ranking.

* **votes** (:class:`KeyframeVotes`): each query keypoint goes to its nearest word of the map's
  matching vocabulary (``match_words``, :mod:`hierloc.match_index`) and is compared with the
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

    def __init__(self, map, ratio: float = 0.8):
        if not (map.has("match_words") and map.has("points_word")):
            raise ValueError("the map has no matching vocabulary (match_words): rebuild it with hierloc map build")
        self.num_keyframes = int(map.num_keyframes)
        self.ratio_sq = float(ratio) ** 2
        self.words = np.ascontiguousarray(map.match_words, dtype=np.float32)
        self.word_sqnorm = np.einsum("ij,ij->i", self.words, self.words)
        points_word = np.asarray(map.points_word, dtype=np.int64)
        order = np.argsort(points_word, kind="stable")
        self.word_start = np.searchsorted(points_word[order], np.arange(len(self.words) + 1))
        self.point_of_row = order  # the map point of each row of the word-sorted descriptors
        self.descriptors = np.ascontiguousarray(np.asarray(map.points_descriptor)[order], dtype=np.float32)
        self.descriptor_sqnorm = np.einsum("ij,ij->i", self.descriptors, self.descriptors)
        self.obs_indptr = np.asarray(map.point_obs_indptr, dtype=np.int64)
        self.obs_keyframe = np.asarray(map.point_obs_keyframe, dtype=np.int64)

    def matched_points(self, descriptors: np.ndarray) -> np.ndarray:
        """The map point matched by each query keypoint that passes the ratio test (int64)."""
        query = np.asarray(descriptors, dtype=np.float32)
        if len(query) == 0 or len(self.descriptors) == 0:
            return np.zeros(0, np.int64)
        word = np.argmin(self.word_sqnorm[None, :] - 2.0 * (query @ self.words.T), axis=1)
        by_word = np.argsort(word, kind="stable")
        bounds = np.searchsorted(word[by_word], np.arange(len(self.words) + 1))
        matched = []
        for w in np.flatnonzero(np.diff(bounds)):
            start, end = self.word_start[w], self.word_start[w + 1]
            if end - start < 2:
                continue  # no second neighbour: no ratio test
            rows = query[by_word[bounds[w] : bounds[w + 1]]]
            distance = self.descriptor_sqnorm[start:end][None, :] - 2.0 * (rows @ self.descriptors[start:end].T)
            two = np.argpartition(distance, 1, axis=1)[:, :2]
            d = np.take_along_axis(distance, two, axis=1) + np.einsum("ij,ij->i", rows, rows)[:, None]
            nearest = np.where(d[:, 0] <= d[:, 1], two[:, 0], two[:, 1])
            d1, d2 = d.min(axis=1), d.max(axis=1)
            keep = d1 < self.ratio_sq * d2
            matched.append(self.point_of_row[start + nearest[keep]])
        return np.concatenate(matched) if matched else np.zeros(0, np.int64)

    def scores(self, descriptors: np.ndarray) -> np.ndarray:
        """Votes per keyframe (float64, K)."""
        points = self.matched_points(descriptors)
        starts, ends = self.obs_indptr[points], self.obs_indptr[points + 1]
        lengths = ends - starts
        if lengths.sum() == 0:
            return np.zeros(self.num_keyframes)
        offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        keyframes = self.obs_keyframe[np.arange(lengths.sum()) + offsets]
        return np.bincount(keyframes, minlength=self.num_keyframes).astype(np.float64)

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
