"""The localization methods that ``hierloc evaluate`` compares, one small registered object each.

A method has an ``id``, a ``title`` (the paper's name), the paper's Recall@0.1m where the paper
has one, ``available(map) -> (bool, reason)`` and ``make(map, profile) -> localize`` where
``localize(image, camera, truth) -> hierloc.localize.localizer.Result`` (``truth``: the query's ground
truth ``world_from_camera``, used by the oracle prior only).

========================  ==============================================================
``direct_freak``          query FREAK against every map point through an LSH index,
                          covisibility filtering, PnP (:mod:`hierloc.eval.direct_freak`)
``mnv_freak``             retrieval prior (MobileNetVLAD), places, FREAK matching against
                          the place's ``points_freak`` (Hamming, ratio test), PnP
``mnv_sift``              hierloc's default: retrieval prior, places, SIFT, PnP
``perfect_sift``          the oracle prior (N keyframes nearest the ground truth): upper bound
``direct_sift``           every keyframe as prior frames: the brute-force reference
``mnv_sift_stream``       ``mnv_sift`` with the queries, in the list's order, as one camera's
                          stream (:class:`hierloc.stream.tracking.Tracker`: tracking prior, guided
                          matching, consistency); ``localize`` takes the query's ``stamp``
``hloc``                  the hloc-style reference (issue 8: same prior frames, 2D-2D matching
                          lifted to 3D, pycolmap's pose); looked up as
                          ``hierloc.eval.hloc.HlocLocalizer`` and skipped while it is absent
========================  ==============================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# Sarlin et al. 2018, Table 4 (Recall@0.1m on their dataset); None where the paper has no row.
PAPER_RECALL_0_1M = {"direct_freak": 0.201, "mnv_freak": 0.139, "mnv_sift": 0.385, "perfect_sift": 0.393}


@dataclass(frozen=True)
class Method:
    id: str
    title: str
    available: Callable  # (map) -> (bool, reason)
    make: Callable  # (map, profile) -> localize(image, camera, truth) -> Result
    prior: str = "retrieval"  # where its prior frames come from (the records' ``prior``)
    stream: bool = False  # the queries are one stream, in order: ``localize(..., stamp=seconds)``

    @property
    def paper_recall(self) -> float | None:
        return PAPER_RECALL_0_1M.get(self.id)


def _always(map) -> tuple[bool, str]:
    return True, ""


def _needs_freak(map) -> tuple[bool, str]:
    if not map.has("points_freak"):
        return False, "the map has no points_freak (build an evaluation map with FREAK: hierloc map build --freak)"
    return True, ""


def _retrieval(map) -> tuple[bool, str]:
    # The model itself is checked when the method is made (Localizer refuses an unusable prior).
    if not map.has("keyframe_global_pca"):
        return False, "the map has no keyframe global descriptors (build it without --no-retrieval)"
    return True, ""


def _retrieval_and_freak(map) -> tuple[bool, str]:
    ok, why = _retrieval(map)
    return (ok, why) if not ok else _needs_freak(map)


# --- the hierarchical localizer, SIFT ------------------------------------------------------------
def _make_hierarchical(prior: str):
    def make(map, profile):
        from ..localize.localizer import Localizer
        from ..localize.priors import oracle_prior_frames

        localizer = Localizer(map, profile.replace(localizer={"prior": prior}))
        num = int(profile.retrieval.num_prior_frames)
        if prior != "oracle":
            return lambda image, camera, truth: localizer.localize(image, camera)

        clusterer = localizer.clusterer

        def localize(image, camera, truth):
            # The oracle ranks the candidates; the clusterer keeps N of them as it does the retrieved ones (issue 18).
            candidates = oracle_prior_frames(map, truth, clusterer.num_candidates(num))
            return localizer.localize(image, camera, prior_frames=clusterer.select_prior(candidates, num))

        return localize

    return make


def _make_stream(map, profile):
    from ..localize.localizer import Localizer
    from ..stream.tracking import Tracker

    tracker = Tracker(Localizer(map, profile.replace(localizer={"prior": "retrieval"})))
    return lambda image, camera, truth, stamp=None: tracker.localize(image, camera, stamp=stamp)


# --- MNV+FREAK: the same loop, FREAK features and a Hamming matcher ------------------------------
class FreakFeatures:
    """SIFT keypoints with FREAK descriptors, as the map builder computes ``points_freak``: the
    SIFT detector on the working image, FREAK at its keypoints; undescribed keypoints dropped."""

    def __init__(self, features_config):
        from ..features import SiftExtractor
        from ..features.freak import create_freak

        self.sift = SiftExtractor(features_config)
        self.freak = create_freak()

    kind = "freak"
    descriptor_dim = 64  # bytes: 512 bits

    def __call__(self, image, camera=None, resize_max=None, max_keypoints=None, contrast_threshold=None):
        from ..features import Features
        from ..features.freak import compute_freak
        from ..images import to_grayscale

        original = to_grayscale(image)
        # Resize here, as the builder does, so FREAK sees the very image SIFT saw (the extractor
        # scales the camera to the image it is given).
        gray = self.sift.resize_to_working(original, resize_max)
        features = self.sift(gray, camera, max_keypoints=max_keypoints, contrast_threshold=contrast_threshold)
        descriptors, valid = compute_freak(self.freak, gray, features.keypoints, features.scales)
        keep = np.flatnonzero(valid)
        return Features(
            features.keypoints[keep],
            np.ascontiguousarray(descriptors[keep]),
            features.scales[keep],
            features.camera,
            gray.shape[1] / original.shape[1],
        )


class FreakPlaceMatcher:
    """The localizer's matcher interface over ``points_freak``: nearest two in Hamming distance
    among the place's points (exact scan: a place has a few thousand points), ratio test."""

    def __init__(self, map, ratio: float):
        self.points_freak = np.ascontiguousarray(map.points_freak, dtype=np.uint8)
        self.ratio = float(ratio)

    def warm_up(self) -> None:
        from .freak_index import hamming_two_nearest

        probe = np.zeros((2, self.points_freak.shape[1]), dtype=np.uint8)
        hamming_two_nearest(probe, probe)

    def match(self, query_descriptors, place, epsilon=None):
        """:class:`hierloc.localize.matching.PlaceMatcher`; the quality (PROSAC's order) is the Hamming
        distance: smaller is better, as the ratio it stands for."""
        from ..localize.matching import Matches
        from .freak_index import hamming_two_nearest

        points = np.asarray(place.point_indices, dtype=np.int64)
        nearest, best, second = hamming_two_nearest(query_descriptors, self.points_freak[points])
        keep = np.flatnonzero((nearest >= 0) & (best < self.ratio * second))
        distance = best[keep].astype(np.float32)
        return Matches(keep, points[nearest[keep]], distance, distance)


def _make_mnv_freak(map, profile):
    from ..localize.localizer import Localizer
    from .direct_freak import DirectFreakConfig

    # The localizer's loop (prior, places, matching, PnP) with FREAK in place of SIFT.
    localizer = Localizer(
        map,
        profile.replace(localizer={"prior": "retrieval"}),
        extractor=FreakFeatures(profile.features),
        matcher=FreakPlaceMatcher(map, DirectFreakConfig().ratio),
    )
    return lambda image, camera, truth: localizer.localize(image, camera)


def _make_direct_freak(map, profile):
    from .direct_freak import DirectFreakLocalizer

    localizer = DirectFreakLocalizer(map, profile)
    return lambda image, camera, truth: localizer.localize(image, camera)


# --- the hloc-style reference (issue 8) ----------------------------------------------------------
def _hloc_available(map) -> tuple[bool, str]:
    from . import hloc

    return hloc.available()


def _make_hloc(map, profile):
    from . import hloc

    localizer = hloc.HlocLocalizer(map, profile)
    return lambda image, camera, truth: localizer.localize(image, camera)


METHODS: dict[str, Method] = {
    m.id: m
    for m in (
        Method("direct_freak", "Direct+FREAK", _needs_freak, _make_direct_freak, "all"),
        Method("mnv_freak", "MNV+FREAK", _retrieval_and_freak, _make_mnv_freak),
        Method("mnv_sift", "MNV+SIFT (hierloc)", _retrieval, _make_hierarchical("retrieval")),
        Method("perfect_sift", "Perfect+SIFT", _always, _make_hierarchical("oracle"), "oracle"),
        Method("direct_sift", "Direct+SIFT (all keyframes)", _always, _make_hierarchical("all"), "all"),
        Method("mnv_sift_stream", "MNV+SIFT, tracked stream", _retrieval, _make_stream, stream=True),
        Method("hloc", "hloc-style (pycolmap)", _hloc_available, _make_hloc),
    )
}
METHOD_IDS = tuple(METHODS)


def resolve_methods(names) -> list[str]:
    """Method ids from the command line: ids, or ``all`` (every registered method)."""
    names = list(names or ["all"])
    if "all" in names:
        return list(METHOD_IDS)
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; use {', '.join(METHOD_IDS)} or all")
    return list(dict.fromkeys(names))
