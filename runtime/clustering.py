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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .numba_setup import njit


@dataclass
class Place:
    prior_frames: np.ndarray  # int32 keyframe indices, in the order they were given
    point_indices: np.ndarray  # int32 3D point indices observed by those frames (each once)

    @property
    def num_frames(self) -> int:
        return len(self.prior_frames)

    @property
    def num_points(self) -> int:
        return len(self.point_indices)


@njit(cache=True, nogil=True)
def find_root(parent, i):
    """Union-find root of ``i`` with path compression (also used by :mod:`hierloc.triangulation`)."""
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

    def __call__(self, prior_frames) -> list[Place]:
        prior = np.asarray(prior_frames)
        if prior.ndim != 1:
            raise ValueError(f"prior_frames must be a 1-D array of keyframe indices, got shape {prior.shape}")
        n = len(prior)
        if n == 0:
            return []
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
        places = []
        for label in ranking:
            frames = self._frames_by_place[frame_start[label] : frame_start[label + 1]]
            points = self._sorted_points[self._point_start[label] : self._point_start[label + 1]]
            places.append(Place(frames, points))
        return places


def cluster_places(map, prior_frames) -> list[Place]:
    """Places of ``prior_frames`` in ``map``, sorted by frames then points (descending).

    A one-shot convenience: allocates its buffers each call and returns arrays that the caller
    owns. The localizer keeps a :class:`Clusterer` instead.
    """
    places = Clusterer(map, max(len(np.atleast_1d(prior_frames)), 1))(prior_frames)
    return [Place(p.prior_frames.copy(), p.point_indices.copy()) for p in places]
