"""Covisibility clustering: prior frames -> places (the paper's Section 3.2).

A *place* is a connected component of the bipartite graph whose nodes are the prior frames
and the 3D points they observe (an edge per observation). Two prior frames land in the same
place when they share at least one point, directly or through other prior frames.

The graph is walked in numba, straight over the map's CSR arrays (``keyframe_obs_indptr``,
``keyframe_obs_point``): union-find over the N prior frames, with a per-point "first frame that
saw it" table that is reset after each call, so a call costs O(observations of the prior
frames), never O(points in the map). All buffers are allocated once per :class:`Clusterer`.

Places are sorted by number of prior frames, then number of points (both descending), then
by the rank of their best prior frame (so equal places keep the retrieval order).

That is the paper's policy (``localizer.places: paper``). Issue 18 measured its weakness on
densely sampled maps: the N nearest keyframes are near-duplicates that see a small part of what
the query sees, so a place is too small (Perfect+SIFT below Direct+SIFT). ``localizer.places:
grown`` (:class:`GrownClusterer`) measures places in what they cover:

1. *diverse prior frames* (:meth:`GrownClusterer.select_prior`): of the retrieved candidates
   (``localizer.prior_candidates``, best first) a frame whose points are mostly already seen by
   the frames kept before it (fewer than ``prior_min_new_points`` of its observations new) is
   skipped for the next candidate, until N are kept (skipped ones fill up if candidates run out);
2. the paper's clustering of those N frames into places (the seeds);
3. *growth*: each place, in rank order, takes the keyframe that observes most of the place's
   points (at least ``place_min_shared``), then the next, through the covisibility graph
   (``point_obs_*``), while it holds fewer than ``place_max_keyframes`` keyframes and the frame's
   new points keep it within ``place_points`` points (the first frame that would overflow ends
   the growth: the budget is a hard cap, retrieved frames excepted, which are never dropped);
   a keyframe that would add fewer than ``place_min_new_points`` of its observations as new
   points is skipped for the next one (it does not spend the keyframe budget on what the place
   already holds).

Places stay disjoint, in keyframes and in points, as the paper's connected components are: every
retrieved frame and its points are claimed by its place before any place grows, and a grown
keyframe (and each of its points not yet in a place) belongs to the first place that reaches it.
The pooled loop concatenates the matches of all places, so disjoint places give it each point
once (no duplicate correspondences in PnP, no point matched twice); merging places that grow
into each other would instead change the per-place loops' hypotheses (``first``/``best``) and
lose the retrieval's ranking of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import PLACE_POLICIES
from ..numba_setup import njit


@dataclass
class Place:
    prior_frames: np.ndarray  # int32 keyframe indices: the retrieved ones in the order given, then the grown ones in the order added
    point_indices: np.ndarray  # int32 3D point indices observed by those frames (each once)
    num_retrieved: int | None = None  # how many of prior_frames were retrieved (None: all of them)

    @property
    def num_grown(self) -> int:
        return 0 if self.num_retrieved is None else self.num_frames - self.num_retrieved

    @property
    def num_frames(self) -> int:
        return len(self.prior_frames)

    @property
    def num_points(self) -> int:
        return len(self.point_indices)


@njit(cache=True, nogil=True)
def find_root(parent, i):
    """Union-find root of ``i`` with path compression (also used by :mod:`hierloc.build.triangulation`)."""
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        following = parent[i]
        parent[i] = root
        i = following
    return root


@njit(cache=True, nogil=True)
def _cluster_kernel(
    indptr,  # int64 K+1
    obs_point,  # int32 O
    prior_frames,  # int32 N
    point_owner,  # int32 P, all -1 on entry and on exit
    touched,  # int32 P scratch: points seen, in first-seen order
    point_label,  # int32 P scratch: place label of touched[i]
    parent,  # int32 N scratch
    frame_label,  # int32 N out: place label of each prior frame
    place_frame_count,  # int32 N out
    place_point_count,  # int32 N out
    place_first_frame,  # int32 N out: smallest prior-frame rank in the place
    sorted_points,  # int32 P out: touched points grouped by place label
    place_point_start,  # int64 N+1 out
):
    n = prior_frames.shape[0]
    for i in range(n):
        parent[i] = i
    num_touched = 0
    for i in range(n):
        frame = prior_frames[i]
        for o in range(indptr[frame], indptr[frame + 1]):
            point = obs_point[o]
            owner = point_owner[point]
            if owner < 0:
                point_owner[point] = i
                touched[num_touched] = point
                num_touched += 1
            else:
                a = find_root(parent, i)
                b = find_root(parent, owner)
                if a != b:
                    # The lower rank becomes the root: labels follow retrieval order.
                    if a < b:
                        parent[b] = a
                    else:
                        parent[a] = b
    # Labels 0..num_places-1 in order of each place's best-ranked frame.
    num_places = 0
    for i in range(n):
        frame_label[i] = -1
    for i in range(n):
        root = find_root(parent, i)
        if frame_label[root] < 0:
            frame_label[root] = num_places
            place_frame_count[num_places] = 0
            place_point_count[num_places] = 0
            place_first_frame[num_places] = i
            num_places += 1
        frame_label[i] = frame_label[root]
        place_frame_count[frame_label[i]] += 1
    for t in range(num_touched):
        point = touched[t]
        label = frame_label[find_root(parent, point_owner[point])]
        point_label[t] = label
        place_point_count[label] += 1
        point_owner[point] = -1  # leave the table clean for the next call
    # Counting sort of the touched points by label (stable: first-seen order within a place).
    place_point_start[0] = 0
    for p in range(num_places):
        place_point_start[p + 1] = place_point_start[p] + place_point_count[p]
    for p in range(num_places):
        place_point_count[p] = 0
    for t in range(num_touched):
        label = point_label[t]
        sorted_points[place_point_start[label] + place_point_count[label]] = touched[t]
        place_point_count[label] += 1
    return num_places, num_touched


class Clusterer:
    """Covisibility clustering with buffers sized once for ``map`` (reused every frame).

    The :class:`Place` arrays returned by :meth:`__call__` are views into those buffers: they
    stay valid until the next call (copy them to keep them longer).
    """

    def __init__(self, map, max_prior_frames: int | None = None):
        self.indptr = np.ascontiguousarray(map.keyframe_obs_indptr, dtype=np.int64)
        self.obs_point = np.ascontiguousarray(map.keyframe_obs_point, dtype=np.int32)
        self.num_keyframes = int(map.num_keyframes)
        num_points = int(map.num_points)
        self._point_owner = np.full(num_points, -1, dtype=np.int32)
        self._touched = np.empty(num_points, dtype=np.int32)
        self._point_label = np.empty(num_points, dtype=np.int32)
        self._sorted_points = np.empty(num_points, dtype=np.int32)
        self._resize(max_prior_frames or self.num_keyframes)

    def _resize(self, n: int) -> None:
        n = max(int(n), 1)
        self._capacity = n
        self._prior = np.empty(n, dtype=np.int32)
        self._parent = np.empty(n, dtype=np.int32)
        self._frame_label = np.empty(n, dtype=np.int32)
        self._frame_count = np.empty(n, dtype=np.int32)
        self._point_count = np.empty(n, dtype=np.int32)
        self._first_frame = np.empty(n, dtype=np.int32)
        self._point_start = np.empty(n + 1, dtype=np.int64)
        self._frames_by_place = np.empty(n, dtype=np.int32)

    def warm_up(self) -> None:
        """Run the kernel once so that numba compiles (or loads its cache) at start-up."""
        self(np.zeros(min(1, self.num_keyframes), dtype=np.int32))

    def num_candidates(self, num: int) -> int:
        """How many prior frames to ask the prior source for, to keep ``num`` (the paper: ``num``)."""
        return int(num)

    def select_prior(self, candidates, num: int) -> np.ndarray:
        """The prior frames kept of ``candidates`` (the paper: all of them)."""
        return candidates

    def _cluster(self, prior_frames):
        """The paper's clustering into the buffers: ``(n, num_places, frame_start, ranking)`` or None
        for no prior frame; place ``ranking[r]`` has frames ``_frames_by_place[frame_start[label]:...]``
        and points ``_sorted_points[_point_start[label]:...]``."""
        prior = np.asarray(prior_frames)
        if prior.ndim != 1:
            raise ValueError(f"prior_frames must be a 1-D array of keyframe indices, got shape {prior.shape}")
        n = len(prior)
        if n == 0:
            return None
        if prior.dtype.kind not in "iu":
            raise ValueError(f"prior_frames must be integer keyframe indices, got dtype {prior.dtype}")
        if prior.min() < 0 or prior.max() >= self.num_keyframes:
            raise ValueError(f"prior_frames: keyframe index outside 0..{self.num_keyframes - 1}")
        if n > self._capacity:
            self._resize(n)
        buffer = self._prior[:n]
        buffer[:] = prior
        # Duplicate frames would be counted twice in a place; keep the first occurrence.
        if n > 1 and len(np.unique(buffer)) != n:
            _, first = np.unique(buffer, return_index=True)
            kept = buffer[np.sort(first)].copy()
            n = len(kept)
            buffer = self._prior[:n]
            buffer[:] = kept
        num_places, _ = _cluster_kernel(
            self.indptr,
            self.obs_point,
            buffer,
            self._point_owner,
            self._touched,
            self._point_label,
            self._parent,
            self._frame_label,
            self._frame_count,
            self._point_count,
            self._first_frame,
            self._sorted_points,
            self._point_start,
        )
        # Frames grouped by place label (stable), for cheap per-place views.
        labels = self._frame_label[:n]
        order = np.argsort(labels, kind="stable")
        self._frames_by_place[:n] = buffer[order]
        frame_start = np.zeros(num_places + 1, dtype=np.int64)
        np.cumsum(self._frame_count[:num_places], out=frame_start[1:])
        # Descending frames, then points, then ascending best rank: lexsort's last key is primary.
        ranking = np.lexsort((self._first_frame[:num_places], -self._point_count[:num_places], -self._frame_count[:num_places]))
        return n, num_places, frame_start, ranking

    def __call__(self, prior_frames) -> list[Place]:
        clustered = self._cluster(prior_frames)
        if clustered is None:
            return []
        _, _, frame_start, ranking = clustered
        places = []
        for label in ranking:
            frames = self._frames_by_place[frame_start[label] : frame_start[label + 1]]
            points = self._sorted_points[self._point_start[label] : self._point_start[label + 1]]
            places.append(Place(frames, points, len(frames)))
        return places


@njit(cache=True, nogil=True)
def _select_kernel(
    indptr,  # int64 K+1
    obs_point,  # int32 O
    candidates,  # int32 M, best first, no duplicates
    num,  # frames to keep
    min_new,  # share of a frame's observations that must be new to the frames kept before it
    seen,  # uint8 P, all 0 on entry and on exit
    touched,  # int32 P scratch
    deferred,  # int32 M scratch
    selected,  # int32 M out
):
    kept = 0
    num_deferred = 0
    num_touched = 0
    for c in range(candidates.shape[0]):
        if kept == num:
            break
        frame = candidates[c]
        total = indptr[frame + 1] - indptr[frame]
        new = 0
        for o in range(indptr[frame], indptr[frame + 1]):
            if seen[obs_point[o]] == 0:
                new += 1
        if kept > 0 and (total == 0 or new < min_new * total):
            deferred[num_deferred] = frame
            num_deferred += 1
            continue
        for o in range(indptr[frame], indptr[frame + 1]):
            point = obs_point[o]
            if seen[point] == 0:
                seen[point] = 1
                touched[num_touched] = point
                num_touched += 1
        selected[kept] = frame
        kept += 1
    # Too few diverse candidates: the skipped ones, best first, rather than fewer than N frames.
    for d in range(num_deferred):
        if kept == num:
            break
        selected[kept] = deferred[d]
        kept += 1
    for t in range(num_touched):
        seen[touched[t]] = 0
    return kept


_SKIPPED = -(1 << 30)  # a score no point count brings back above 0


@njit(cache=True, nogil=True, inline="always")
def _score_keyframes_of(point, point_indptr, point_obs_keyframe, frame_owner, score, candidates, num_candidates):
    """A point joined the place: each unclaimed keyframe observing it scores one more shared point
    (first-touched keyframes listed in ``candidates``). Returns the new candidate count."""
    for o in range(point_indptr[point], point_indptr[point + 1]):
        keyframe = point_obs_keyframe[o]
        if frame_owner[keyframe] < 0:
            if score[keyframe] == 0:
                candidates[num_candidates] = keyframe
                num_candidates += 1
            score[keyframe] += 1
    return num_candidates


@njit(cache=True, nogil=True)
def _grow_kernel(
    indptr,  # int64 K+1: keyframe -> observations
    obs_point,  # int32 O
    point_indptr,  # int64 P+1: point -> observations
    point_obs_keyframe,  # int32 O
    ranking,  # int64 R: seed labels, best place first
    seed_frame_start,  # int64 R+1 (by label)
    seed_frames,  # int32: seed frames grouped by label
    seed_point_start,  # int64 R+1 (by label)
    seed_points,  # int32: seed points grouped by label
    max_points,  # place_points
    max_frames,  # place_max_keyframes
    min_shared,  # place_min_shared
    min_new,  # place_min_new_points: share of a keyframe's observations that must be new to the place
    frame_owner,  # int32 K, all -1 on entry and on exit
    point_owner,  # int32 P, all -1 on entry and on exit
    score,  # int32 K, all 0 on entry and on exit: the current place's points each keyframe observes
    candidates,  # int32 K scratch: keyframes with a score, in first-touched order
    out_frames,  # int32 K out: the places' frames, place after place
    out_points,  # int32 P out
    frame_start,  # int64 R+1 out (by rank)
    point_start,  # int64 R+1 out (by rank)
):
    num_places = ranking.shape[0]
    # Every retrieved frame and its points belong to their place before any place grows: growth
    # never takes another place's retrieved evidence.
    for r in range(num_places):
        label = ranking[r]
        for i in range(seed_frame_start[label], seed_frame_start[label + 1]):
            frame_owner[seed_frames[i]] = r
        for i in range(seed_point_start[label], seed_point_start[label + 1]):
            point_owner[seed_points[i]] = r
    num_frames_out = 0
    num_points_out = 0
    for r in range(num_places):
        label = ranking[r]
        frame_start[r] = num_frames_out
        point_start[r] = num_points_out
        for i in range(seed_frame_start[label], seed_frame_start[label + 1]):
            out_frames[num_frames_out] = seed_frames[i]
            num_frames_out += 1
        num_candidates = 0
        for i in range(seed_point_start[label], seed_point_start[label + 1]):
            point = seed_points[i]
            out_points[num_points_out] = point
            num_points_out += 1
            num_candidates = _score_keyframes_of(point, point_indptr, point_obs_keyframe, frame_owner, score, candidates, num_candidates)
        frames = num_frames_out - frame_start[r]
        points = num_points_out - point_start[r]
        while frames < max_frames and points < max_points:
            best = -1
            best_score = 0
            for c in range(num_candidates):
                keyframe = candidates[c]
                if frame_owner[keyframe] < 0 and score[keyframe] > best_score:
                    best = keyframe
                    best_score = score[keyframe]
            if best < 0 or best_score < min_shared:
                break
            new = 0
            for o in range(indptr[best], indptr[best + 1]):
                if point_owner[obs_point[o]] < 0:
                    new += 1
            if new < min_new * (indptr[best + 1] - indptr[best]):
                # A near-duplicate of the place: it would spend the keyframe budget on points the
                # place has. Out of this place's growth (a later place may still take it).
                score[best] = _SKIPPED
                continue
            if points + new > max_points:
                break
            frame_owner[best] = r
            out_frames[num_frames_out] = best
            num_frames_out += 1
            frames += 1
            for o in range(indptr[best], indptr[best + 1]):
                point = obs_point[o]
                if point_owner[point] >= 0:
                    continue
                point_owner[point] = r
                out_points[num_points_out] = point
                num_points_out += 1
                points += 1
                num_candidates = _score_keyframes_of(
                    point, point_indptr, point_obs_keyframe, frame_owner, score, candidates, num_candidates
                )
        for c in range(num_candidates):
            score[candidates[c]] = 0
    frame_start[num_places] = num_frames_out
    point_start[num_places] = num_points_out
    # Leave the tables clean for the next call.
    for i in range(num_frames_out):
        frame_owner[out_frames[i]] = -1
    for i in range(num_points_out):
        point_owner[out_points[i]] = -1
    return num_frames_out, num_points_out


class GrownClusterer(Clusterer):
    """``localizer.places: grown`` (the module doc): diverse prior frames, the paper's places as
    seeds, each grown through the covisibility graph to ``place_points`` points. Buffers are
    sized once for ``map``; the :class:`Place` arrays are views valid until the next call.

    :meth:`select_prior` has buffers of its own: the localizer may run it in the prior worker
    while the main thread clusters the previous frame."""

    def __init__(
        self,
        map,
        max_prior_frames: int | None = None,
        place_points: int = 4000,
        place_max_keyframes: int = 80,
        place_min_shared: int = 3,
        place_min_new_points: float = 0.3,
        prior_candidates: int = 0,
        prior_min_new_points: float = 0.0,
    ):
        super().__init__(map, max_prior_frames)
        self.place_points = int(place_points)
        self.place_max_keyframes = int(place_max_keyframes)
        self.place_min_shared = int(place_min_shared)
        self.place_min_new_points = float(place_min_new_points)
        self.prior_candidates = int(prior_candidates)
        self.prior_min_new_points = float(prior_min_new_points)
        self.point_indptr = np.ascontiguousarray(map.point_obs_indptr, dtype=np.int64)
        self.point_obs_keyframe = np.ascontiguousarray(map.point_obs_keyframe, dtype=np.int32)
        num_points = int(map.num_points)
        k = self.num_keyframes
        self._frame_owner = np.full(k, -1, dtype=np.int32)
        self._grow_point_owner = np.full(num_points, -1, dtype=np.int32)
        self._score = np.zeros(k, dtype=np.int32)
        self._candidates = np.empty(k, dtype=np.int32)
        self._out_frames = np.empty(k, dtype=np.int32)
        self._out_points = np.empty(num_points, dtype=np.int32)
        self._out_frame_start = np.empty(k + 1, dtype=np.int64)
        self._out_point_start = np.empty(k + 1, dtype=np.int64)
        self._seen = np.zeros(num_points, dtype=np.uint8)
        self._seen_touched = np.empty(num_points, dtype=np.int32)
        self._select_deferred = np.empty(k, dtype=np.int32)
        self._selected = np.empty(k, dtype=np.int32)

    def warm_up(self) -> None:
        super().warm_up()
        if self.num_keyframes:
            self.select_prior(np.zeros(1, dtype=np.int32), 1)

    def num_candidates(self, num: int) -> int:
        return max(int(num), self.prior_candidates)

    def select_prior(self, candidates, num: int) -> np.ndarray:
        """``num`` frames of ``candidates`` (best first), each adding at least
        ``prior_min_new_points`` of its observations as new points to the frames kept before it
        (the first always kept); skipped ones fill up, best first, if too few qualify. A copy."""
        frames = np.asarray(candidates).reshape(-1)
        num = int(num)
        if len(frames) == 0 or num <= 0:
            return np.zeros(0, dtype=np.int32)
        if frames.dtype.kind not in "iu" or frames.min() < 0 or frames.max() >= self.num_keyframes:
            raise ValueError(f"candidates: integer keyframe indices in 0..{self.num_keyframes - 1} expected")
        if self.prior_min_new_points <= 0 or len(frames) <= num:
            return frames[:num].astype(np.int32)
        _, first = np.unique(frames, return_index=True)
        frames = frames[np.sort(first)].astype(np.int32)
        kept = _select_kernel(
            self.indptr,
            self.obs_point,
            frames,
            num,
            self.prior_min_new_points,
            self._seen,
            self._seen_touched,
            self._select_deferred,
            self._selected,
        )
        return self._selected[:kept].copy()

    def __call__(self, prior_frames) -> list[Place]:
        clustered = self._cluster(prior_frames)
        if clustered is None:
            return []
        _, num_places, seed_frame_start, ranking = clustered
        _grow_kernel(
            self.indptr,
            self.obs_point,
            self.point_indptr,
            self.point_obs_keyframe,
            ranking,
            seed_frame_start,
            self._frames_by_place,
            self._point_start,
            self._sorted_points,
            self.place_points,
            self.place_max_keyframes,
            self.place_min_shared,
            self.place_min_new_points,
            self._frame_owner,
            self._grow_point_owner,
            self._score,
            self._candidates,
            self._out_frames,
            self._out_points,
            self._out_frame_start,
            self._out_point_start,
        )
        places = []
        for r, label in enumerate(ranking):
            frames = self._out_frames[self._out_frame_start[r] : self._out_frame_start[r + 1]]
            points = self._out_points[self._out_point_start[r] : self._out_point_start[r + 1]]
            places.append(Place(frames, points, int(seed_frame_start[label + 1] - seed_frame_start[label])))
        return places


def make_clusterer(map, localizer_config, max_prior_frames: int | None = None) -> Clusterer:
    """The clusterer of ``localizer_config.places``: ``paper`` (:class:`Clusterer`) or ``grown``
    (:class:`GrownClusterer`, with the ``place_*`` and ``prior_*`` budgets)."""
    policy = getattr(localizer_config, "places", "paper")
    if policy == "paper":
        return Clusterer(map, max_prior_frames)
    if policy == "grown":
        c = localizer_config
        return GrownClusterer(
            map,
            max_prior_frames,
            place_points=c.place_points,
            place_max_keyframes=c.place_max_keyframes,
            place_min_shared=c.place_min_shared,
            place_min_new_points=c.place_min_new_points,
            prior_candidates=c.prior_candidates,
            prior_min_new_points=c.prior_min_new_points,
        )
    raise ValueError(f"localizer.places must be one of {PLACE_POLICIES}, got {policy!r}")


def cluster_places(map, prior_frames) -> list[Place]:
    """Places of ``prior_frames`` in ``map``, sorted by frames then points (descending).

    A one-shot convenience: allocates its buffers each call and returns arrays that the caller
    owns. The localizer keeps a :class:`Clusterer` instead.
    """
    places = Clusterer(map, max(len(np.atleast_1d(prior_frames)), 1))(prior_frames)
    return [Place(p.prior_frames.copy(), p.point_indices.copy(), p.num_retrieved) for p in places]
