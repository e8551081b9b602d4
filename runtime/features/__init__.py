"""Local features: SIFT (OpenCV, :mod:`.sift`) or XFeat (:mod:`.xfeat`) on a grayscale image at the
profile's working resolution; :func:`make_extractor` picks by ``features.kind``.

Used both when a map is built and for every query, so that both sides see the same detector.
Keypoints are returned in hierloc pixels (see :mod:`hierloc.geometry`) of the *resized* image,
with the camera scaled to match. The shared rules are in :mod:`.base`; image files are
:mod:`hierloc.images`.
"""

from __future__ import annotations

from ..config import FeaturesConfig
from .base import Extractor, ExtractorBase, Features, aspect_problem, camera_for, working_size
from .sift import SiftExtractor, root_sift

__all__ = [
    "Extractor",
    "ExtractorBase",
    "Features",
    "SiftExtractor",
    "aspect_problem",
    "camera_for",
    "make_extractor",
    "root_sift",
    "working_size",
]


def make_extractor(features: FeaturesConfig, accelerator=None) -> Extractor:
    """The extractor of ``features.kind``; ``accelerator``: the :class:`hierloc.config.RetrievalConfig`
    whose providers the XFeat network runs under (one policy for both networks)."""
    if features.kind == "xfeat":
        from .xfeat import XFeatExtractor  # ONNX Runtime sessions: only for profiles that use it

        return XFeatExtractor(features, accelerator)
    return SiftExtractor(features)
