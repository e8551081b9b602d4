"""The place search (the paper's Figure 2, right half): for each place, its 2D-3D matches and a
pose that passes the acceptance test.

``localizer.place_loop``:

* ``first`` (the paper): places in order, the first accepted pose ends the search;
* ``best``: every place is tried, the accepted pose with the most inliers wins;
* ``pooled``: the matches of every place go into one PnP (hloc's ``pose_from_cluster``).

One loop serves all three: ``pooled`` is one group of all places, ``first``/``best`` a group per
place. Before each group after the first, the frame's budget (:mod:`hierloc.localize.governor`) may stop
the search; each group tried leaves a :class:`Trial` on the result (what ``hierloc-bench
calibrate`` fits its cost model to).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .clustering import Place


def check_places(places: list, descriptors: np.ndarray, matcher, track_lengths: np.ndarray, num_points: int, epsilon: float) -> list:
    """``places`` ordered by a cheap check (issue 32), so that a wrong first place costs little: the
    query's matches to each place's ``num_points`` most observed points (the ones most likely seen
    again), most first; ties keep the given (retrieval) order. 0 points or one place: as given."""
    if num_points <= 0 or len(places) < 2 or len(descriptors) == 0:
        return places
    counts = np.empty(len(places), np.int64)
    for i, place in enumerate(places):
        points = np.asarray(place.point_indices)
        if len(points) > num_points:
            points = points[np.argsort(-track_lengths[points], kind="stable")[:num_points]]
        probe = Place(place.prior_frames, np.ascontiguousarray(points, dtype=np.int32), place.num_retrieved)
        counts[i] = len(matcher.match(descriptors, probe, epsilon).query)
    return [places[i] for i in np.argsort(-counts, kind="stable")]


class Trial(NamedTuple):
    """One matching + PnP attempt of a frame (a place, or the pooled places)."""

    epsilon: float
    keypoints: int
    points: int  # 3D points of the place(s)
    matches: int
    iterations: int  # RANSAC iterations granted (0: too few matches for PnP)
    match_ms: float
    pnp_ms: float


class Correspondences:
    """The 2D/3D match buffers of a frame (working-image pixels, map points, PROSAC quality),
    sized once: pooled and per-observation matching may give a keypoint several matches."""

    def __init__(self, points_xyz: np.ndarray, capacity: int):
        self._xyz = points_xyz
        self.points_2d = np.empty((capacity, 2), dtype=np.float64)
        self.points_3d = np.empty((capacity, 3), dtype=np.float64)
        self.quality = np.empty(capacity, dtype=np.float32)
        self.point_ids = np.empty(capacity, dtype=np.int64)  # the map point of each match (the tracker's covisibility)
        self.count = 0

    def clear(self) -> None:
        self.count = 0

    def add(self, keypoints: np.ndarray, matches) -> None:
        """Append ``matches`` (:class:`hierloc.localize.matching.Matches`) of the query's ``keypoints``;
        what does not fit the buffers is dropped."""
        n = min(len(matches.query), len(self.points_2d) - self.count)
        if n <= 0:
            return
        start, end = self.count, self.count + n
        np.take(keypoints, matches.query[:n], axis=0, out=self.points_2d[start:end], mode="clip")
        np.take(self._xyz, matches.point[:n], axis=0, out=self.points_3d[start:end], mode="clip")
        self.quality[start:end] = matches.ratio[:n]
        self.point_ids[start:end] = matches.point[:n]
        self.count = end

    def view(self):
        n = self.count
        return self.points_2d[:n], self.points_3d[:n], self.quality[:n]

    def inliers(self, estimate):
        """Copies of the inlier matches (the buffers are reused by the next place; the pose
        covariance needs them): pixels, points, map point ids."""
        return self.points_2d[estimate.inliers], self.points_3d[estimate.inliers], self.point_ids[estimate.inliers]


@dataclass
class SearchOutcome:
    estimate: object = None  # hierloc.localize.pose.PoseEstimate, accepted; None: no pose
    place: int = -1  # index of the place that gave the pose (-1: none, or pooled)
    place_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    num_matches: int = 0  # of the pose's group, or of the last group tried
    tried: int = 0
    reason: str = ""
    trials: list = field(default_factory=list)
    inliers_2d: np.ndarray | None = None
    inliers_3d: np.ndarray | None = None
    inlier_ids: np.ndarray | None = None  # map point ids of the inliers
    # what gave the pose: "places", "direct" (every map point), "guided" (hierloc.stream.tracking), "rerank" (the
    # re-rank's verified pose, Localizer._rerank_pose), "flow" (hierloc.stream.flow); "" without a pose
    path: str = ""


class PlaceSearch:
    """``search.run(features, places, budget) -> SearchOutcome``: matching (``matcher``, a
    :class:`hierloc.localize.matching.PlaceMatcher`) and the pose stage (:class:`hierloc.localize.pose.PoseStage`)."""

    def __init__(
        self,
        matcher,
        pose_stage,
        correspondences: Correspondences,
        loop: str,
        profiler,
        direct: Place | None = None,
        fallback: bool = False,
    ):
        """``direct``: the whole map as one place (every keyframe and point) for :meth:`run_direct`;
        ``fallback``: :meth:`run` tries it when every place failed and the budget predicts it fits."""
        self.matcher = matcher
        self.pose = pose_stage
        self.correspondences = correspondences
        self.loop = loop
        self.profiler = profiler
        self.direct = direct
        self.fallback = fallback and direct is not None

    def run_direct(self, features, budget, outcome: SearchOutcome | None = None) -> SearchOutcome:
        """Match every map point (:attr:`direct`) in one PnP; ``outcome``: the places' failed search."""
        outcome = outcome or SearchOutcome()
        outcome.tried += 1
        estimate, why, num_matches = self._try(features, [self.direct], "direct", budget, outcome)
        outcome.num_matches = num_matches
        if estimate is None:
            outcome.reason = f"{outcome.reason}; {why}" if outcome.reason else why
            return outcome
        outcome.estimate, outcome.place, outcome.place_frames, outcome.path = estimate, -1, self.direct.prior_frames, "direct"
        outcome.inliers_2d, outcome.inliers_3d, outcome.inlier_ids = self.correspondences.inliers(estimate)
        outcome.reason = ""
        return outcome

    def groups(self, places: list[Place]) -> list[list[Place]]:
        return [places] if self.loop == "pooled" and places else [[place] for place in places]

    def run(self, features, places: list[Place], budget) -> SearchOutcome:
        outcome = SearchOutcome(reason="no place: the prior frames observe no 3D points" if not places else "")
        pooled = self.loop == "pooled"
        best_matches = 0
        for index, group in enumerate(self.groups(places)):
            stop = budget.stop_before(index, sum(p.num_points for p in group), outcome.tried, len(features))
            if stop:
                outcome.reason = f"{outcome.reason or 'no valid pose'}; {stop}"
                break
            outcome.tried += len(group)
            estimate, why, num_matches = self._try(features, group, "pooled" if pooled else f"place {index}", budget, outcome)
            outcome.num_matches = num_matches
            if estimate is None:
                outcome.reason = why
                continue
            if outcome.estimate is None or estimate.num_inliers > outcome.estimate.num_inliers:
                frames = np.concatenate([p.prior_frames for p in group]) if pooled else group[0].prior_frames.copy()
                outcome.estimate, outcome.place, outcome.place_frames = estimate, -1 if pooled else index, frames
                outcome.inliers_2d, outcome.inliers_3d, outcome.inlier_ids = self.correspondences.inliers(estimate)
                best_matches = num_matches
            if self.loop == "first":
                break
        if outcome.estimate is not None:
            outcome.num_matches, outcome.reason, outcome.path = best_matches, "", "places"
        elif self.fallback and len(features):
            if budget.direct_fits(self.direct.num_points, len(features)):
                return self.run_direct(features, budget, outcome)
            outcome.reason = f"{outcome.reason or 'no valid pose'}; direct fallback: matching every point cannot fit in the budget"
        return outcome

    def _try(self, features, group: list[Place], label: str, budget, outcome: SearchOutcome):
        """Match one group and solve its pose: (accepted estimate or None, why, matches)."""
        correspondences = self.correspondences
        correspondences.clear()
        epsilon = float(budget.knobs.epsilon)
        # Trials are measurements: the wall clock, not the deadlines' (tests inject that one).
        match_start = time.perf_counter()
        with self.profiler.stage("matching"):
            for place in group:
                correspondences.add(features.keypoints, self.matcher.match(features.descriptors, place, epsilon))
        num_matches = correspondences.count
        iterations = budget.pose_iterations(num_matches, int(budget.knobs.pose_iterations))
        pose_start = time.perf_counter()
        points_2d, points_3d, quality = correspondences.view()
        estimate, why, granted = self.pose.solve(points_2d, points_3d, quality, features.camera, label, budget.deadline, iterations)
        points = sum(p.num_points for p in group)
        match_ms, pnp_ms = (pose_start - match_start) * 1e3, (time.perf_counter() - pose_start) * 1e3
        outcome.trials.append(Trial(epsilon, len(features), points, num_matches, granted, match_ms, pnp_ms))
        return estimate, why, num_matches
