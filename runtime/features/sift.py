"""SIFT (OpenCV), optionally RootSIFT, on the working image (:class:`~.base.ExtractorBase`)."""

from __future__ import annotations

import cv2
import numpy as np

from ..config import FeaturesConfig
from ..geometry import Camera, opencv_to_pixel
from ..numba_setup import njit
from .base import ExtractorBase, Features


class SiftExtractor(ExtractorBase):
    """One SIFT detector, created once and reused for every image."""

    kind = "sift"
    descriptor_dim = 128

    def __init__(self, config: FeaturesConfig | None = None):
        self.config = config or FeaturesConfig()
        # descriptorType by keyword: positionally the 6th argument is enable_precise_upscale.
        self._sift = cv2.SIFT_create(
            nfeatures=self.config.max_keypoints,
            nOctaveLayers=3,  # OpenCV's defaults; the descriptorType overload requires all of them
            contrastThreshold=self.config.contrast_threshold,
            edgeThreshold=self.config.edge_threshold,
            sigma=1.6,
            descriptorType=cv2.CV_8U,
        )
        self._nfeatures = int(self.config.max_keypoints)
        self._contrast = float(self.config.contrast_threshold)

    @property
    def descriptor_kind(self) -> str:
        """The map's ``local_descriptor.kind`` these descriptors match: sift or rootsift."""
        return "rootsift" if self.config.root_sift else "sift"

    def descriptor_space(self, width: int = 0, height: int = 0) -> str | None:
        """What else a map's descriptors must come from to compare with these: nothing (the kind
        says it; XFeat's: its weights)."""
        return None

    def __call__(
        self,
        image: np.ndarray,
        camera: Camera | None = None,
        resize_max: int | None = None,
        max_keypoints: int | None = None,
        contrast_threshold: float | None = None,
    ) -> Features:
        """``resize_max``, ``max_keypoints`` and ``contrast_threshold`` override the config for this
        call (the governor's knobs; a stream's frames, ``stream.contrast_threshold``)."""
        max_keypoints = int(max_keypoints or self.config.max_keypoints)
        if max_keypoints != self._nfeatures:
            self._sift.setNFeatures(max_keypoints)
            self._nfeatures = max_keypoints
        contrast = float(contrast_threshold or self.config.contrast_threshold)
        if contrast != self._contrast:
            self._sift.setContrastThreshold(contrast)
            self._contrast = contrast
        gray, working_camera, scale_x = self.prepare(image, camera, resize_max)
        keypoints, descriptors = self._sift.detectAndCompute(gray, None)
        if descriptors is None or len(keypoints) == 0:
            xy = np.zeros((0, 2), dtype=np.float64)
            descriptors = np.zeros((0, 128), dtype=np.uint8)
            sizes = np.zeros(0, dtype=np.float32)
        else:
            keypoints = keypoints[:max_keypoints]
            descriptors = descriptors[:max_keypoints]
            xy = opencv_to_pixel(np.array([k.pt for k in keypoints], dtype=np.float64))
            sizes = np.array([k.size for k in keypoints], dtype=np.float32)
            if descriptors.dtype != np.uint8:
                descriptors = np.clip(descriptors, 0, 255).astype(np.uint8)
            if self.config.root_sift:
                descriptors = root_sift(descriptors)
        return Features(xy, np.ascontiguousarray(descriptors), sizes, working_camera, scale_x)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square root, requantised to uint8
    as x512 (COLMAP's L1_ROOT quantisation), in float32 as numpy would (the sums of uint8 values are
    exact in any order, division and square root correctly rounded, halves to even): one pass a row
    (:func:`_root_sift_rows`; issue 31: numpy's six passes over a frame's 2,000 cost twice its 0.17 ms)."""
    descriptors = np.ascontiguousarray(descriptors)
    out = np.empty(descriptors.shape, np.uint8)
    if descriptors.size:
        _root_sift_rows(descriptors, out)
    return out


@njit(cache=True, nogil=True)
def _root_sift_rows(descriptors, out):
    for i in range(descriptors.shape[0]):
        total = np.float32(0.0)
        for j in range(descriptors.shape[1]):
            total += np.float32(descriptors[i, j])
        total = max(total, np.float32(1e-12))
        for j in range(descriptors.shape[1]):
            value = np.rint(np.sqrt(np.float32(descriptors[i, j]) / total) * np.float32(512.0))
            out[i, j] = np.uint8(min(max(value, np.float32(0.0)), np.float32(255.0)))
