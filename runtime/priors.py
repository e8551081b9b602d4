"""Sources of prior frames: the N map keyframes a query is matched against.

* ``retrieval``: global-descriptor retrieval (:class:`hierloc.retrieval.RetrievalPrior`, the
  paper's pipeline); needs the retrieval model and a map that carries keyframe descriptors.
* ``oracle``: the keyframes nearest to the ground-truth pose, in position and viewing direction
  (the paper's "Perfect" baseline). Needs the ground truth, so it is for evaluation only: the
  caller computes it with :func:`oracle_prior_frames` and passes it to ``localize``.
* ``all``: every keyframe (direct matching against the whole map, clustered into places).

Every source returns int32 keyframe indices, best first.
"""

from __future__ import annotations

import numpy as np

PRIOR_SOURCES = ("retrieval", "oracle", "all")


def all_prior_frames(map) -> np.ndarray:
    return np.arange(map.num_keyframes, dtype=np.int32)


def oracle_prior_frames(map, world_from_camera: np.ndarray, num: int, max_angle_deg: float = 60.0) -> np.ndarray:
    """The ``num`` keyframes nearest to a (ground-truth) pose in position and viewing direction.

    Keyframes looking within ``max_angle_deg`` of the query's optical axis are ranked by camera
    centre distance; if fewer than ``num`` qualify, the others follow, ranked by angle. Position
    alone would pick a keyframe facing away; direction alone one across the scene.
    """
    poses = np.asarray(map.keyframe_world_from_camera)
    if len(poses) == 0:
        return np.zeros(0, dtype=np.int32)
    centres = poses[:, :3, 3]
    axes = poses[:, :3, 2]
    query_centre = world_from_camera[:3, 3]
    query_axis = world_from_camera[:3, 2]
    distance = np.linalg.norm(centres - query_centre, axis=1)
    cos_angle = np.clip(axes @ query_axis, -1.0, 1.0)
    facing = cos_angle >= np.cos(np.radians(max_angle_deg))
    near = np.flatnonzero(facing)[np.argsort(distance[facing], kind="stable")]
    rest = np.flatnonzero(~facing)[np.argsort(-cos_angle[~facing], kind="stable")]
    return np.concatenate([near, rest])[: int(num)].astype(np.int32)


class AllSource:
    def __init__(self, map):
        self._frames = all_prior_frames(map)
        self.last_timings = {}

    def prior_frames(self, image_gray: np.ndarray, num: int) -> np.ndarray:
        return self._frames


def make_prior_source(name: str, map, profile):
    """The prior source named in the profile (``oracle`` has none: the caller passes frames)."""
    if name == "all":
        return AllSource(map)
    if name == "retrieval":
        from .retrieval import RetrievalPrior

        return RetrievalPrior(map, profile)  # ValueError/OSError: no model, no keyframe descriptors
    if name == "oracle":
        return None
    raise ValueError(f"unknown prior source {name!r}; use one of {PRIOR_SOURCES}")
