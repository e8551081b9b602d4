"""SIFT (OpenCV), optionally RootSIFT, on the working image (:class:`~.base.ExtractorBase`)."""

from __future__ import annotations

import cv2
import numpy as np

from ..config import FeaturesConfig
from ..geometry import Camera, opencv_to_pixel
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
        self._root_buffer = np.empty((self.config.max_keypoints, 128), dtype=np.float32)
        self._nfeatures = int(self.config.max_keypoints)

    @property
    def descriptor_kind(self) -> str:
        """The map's ``local_descriptor.kind`` these descriptors match: sift or rootsift."""
        return "rootsift" if self.config.root_sift else "sift"

    def descriptor_space(self, width: int = 0, height: int = 0) -> str | None:
        """What else a map's descriptors must come from to compare with these: nothing (the kind
        says it; XFeat's: its weights)."""
        return None

    def __call__(
        self, image: np.ndarray, camera: Camera | None = None, resize_max: int | None = None, max_keypoints: int | None = None
    ) -> Features:
        """``resize_max`` and ``max_keypoints`` override the config for this call (the governor's knobs)."""
        max_keypoints = int(max_keypoints or self.config.max_keypoints)
        if max_keypoints != self._nfeatures:
            self._sift.setNFeatures(max_keypoints)
            self._nfeatures = max_keypoints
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
                descriptors = root_sift(descriptors, self._root_buffer)
        return Features(xy, np.ascontiguousarray(descriptors), sizes, working_camera, scale_x)


def root_sift(descriptors: np.ndarray, buffer: np.ndarray | None = None) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square root, requantised to uint8
    as x512 (COLMAP's L1_ROOT quantisation). ``buffer``: float32 scratch of at least N x 128, so
    a frame allocates only the uint8 result."""
    n = len(descriptors)
    d = np.empty((n, descriptors.shape[1]), np.float32) if buffer is None or len(buffer) < n else buffer[:n]
    d[...] = descriptors
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    np.sqrt(d, out=d)
    d *= 512.0
    np.round(d, out=d)
    np.clip(d, 0, 255, out=d)
    out = np.empty((n, descriptors.shape[1]), np.uint8)
    out[...] = d
    return out
