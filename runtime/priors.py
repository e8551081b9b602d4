"""Sources of prior frames: the N map keyframes a query is matched against.

* ``retrieval``: global-descriptor retrieval (:mod:`hierloc.retrieval`, the paper's pipeline);
  plugged in when that module is installed and the map carries keyframe descriptors.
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


def retrieval_available() -> tuple[bool, str]:
    """Whether the retrieval source can be used here, and why not."""
    try:
        from . import retrieval  # noqa: F401
    except ImportError as error:
        return False, f"hierloc.retrieval is not available ({error})"
    if not hasattr(retrieval, "RetrievalPrior"):
        return False, "hierloc.retrieval has no RetrievalPrior"
    return True, ""


class RetrievalSource:
    """Adapter over ``hierloc.retrieval.RetrievalPrior(map, profile)``.

    ``prior_frames(image_gray, num)`` returns keyframe indices; ``last_timings`` holds the
    ``network`` and ``global_search`` milliseconds of the last call.
    """

    def __init__(self, map, profile):
        available, why = retrieval_available()
        if not available:
            raise RuntimeError(
                f"prior source 'retrieval' is not usable: {why}; use --prior all or oracle, "
                "or pass prior_frames to localize()"
            )
        from .retrieval import RetrievalPrior

        try:
            self._prior = RetrievalPrior(map, profile)
        except (ValueError, OSError) as error:  # no model file, a map without keyframe descriptors
            raise RuntimeError(
                f"prior source 'retrieval' is not usable: {error}; use --prior all or oracle, "
                "or pass prior_frames to localize()"
            ) from None

    def prior_frames(self, image_gray: np.ndarray, num: int) -> np.ndarray:
        frames = np.asarray(self._prior.prior_frames(image_gray, int(num)), dtype=np.int32)
        return frames

    @property
    def last_timings(self) -> dict:
        return dict(getattr(self._prior, "last_timings", {}) or {})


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
        return RetrievalSource(map, profile)
    if name == "oracle":
        return None
    raise ValueError(f"unknown prior source {name!r}; use one of {PRIOR_SOURCES}")
