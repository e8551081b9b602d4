"""What every local-feature extractor shares (LightGlue's ``Extractor`` shape): the
:class:`Features` it returns, the working-resolution rule, and the camera-vs-frame aspect rule.

An extractor is called as ``extractor(image, camera, *, resize_max=None, max_keypoints=None)``
(:class:`Extractor`); :meth:`ExtractorBase.prepare` does the grayscale conversion, the aspect check
and the resize once, so that SIFT and XFeat only run their detector on the working image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from ..config import FeaturesConfig
from ..geometry import Camera
from ..images import to_grayscale


@dataclass
class Features:
    keypoints: np.ndarray  # float64 Nx2, hierloc pixels in the working image
    descriptors: np.ndarray  # SIFT: uint8 Nx128; XFeat: float32 Nx64, unit length
    scales: np.ndarray  # float32 N, keypoint size in working pixels
    camera: Camera  # intrinsics of the working image
    scale: float  # working size / original size

    def __len__(self) -> int:
        return len(self.keypoints)


class Extractor(Protocol):
    """What the localizer and map building call; baselines (FREAK) implement it too."""

    kind: str
    descriptor_dim: int

    def __call__(
        self,
        image: np.ndarray,
        camera: Camera | None = None,
        resize_max: int | None = None,
        max_keypoints: int | None = None,
        contrast_threshold: float | None = None,
    ) -> Features: ...


def working_size(width: int, height: int, scale: float) -> tuple[int, int]:
    """The working image size for a scale from :meth:`ExtractorBase.working_scale` (< 1: resized)."""
    if scale < 1.0:
        return int(round(width * scale)), int(round(height * scale))
    return width, height


def aspect_problem(camera: Camera, width: int, height: int) -> str | None:
    """Why ``camera`` cannot describe a ``width`` x ``height`` frame, or None. A frame may arrive
    resized from the camera's size, but only uniformly: another aspect means the intrinsics of
    another camera, or a crop."""
    if abs(camera.width * height - camera.height * width) > 0.01 * camera.width * height:
        return (
            f"frame is {width}x{height}, the intrinsics are for {camera.width}x{camera.height}: "
            "the aspect ratios differ (wrong intrinsics for this image)"
        )
    return None


def camera_for(camera: Camera | None, width: int, height: int) -> Camera | None:
    """``camera`` scaled to a ``width`` x ``height`` frame; ``ValueError`` if the aspect differs."""
    if camera is None or (camera.width, camera.height) == (width, height):
        return camera
    problem = aspect_problem(camera, width, height)
    if problem:
        raise ValueError(problem)
    return camera.scaled(width / camera.width, height / camera.height)


class ExtractorBase:
    """The resize and camera rules of :class:`Extractor`, written once for SIFT and XFeat."""

    config: FeaturesConfig

    def working_scale(self, width: int, height: int, resize_max: int | None = None) -> float:
        return min(1.0, (resize_max or self.config.resize_max) / max(width, height))

    def resize_to_working(self, image: np.ndarray, resize_max: int | None = None) -> np.ndarray:
        """The image at the working resolution (longer side at most ``resize_max``, INTER_AREA),
        or the image itself. The one resize rule: map building and the FREAK baseline call it
        so that FREAK sees the very image the extractor saw."""
        height, width = image.shape[:2]
        scale = self.working_scale(width, height, resize_max)
        if scale >= 1.0:
            return image
        return cv2.resize(image, working_size(width, height, scale), interpolation=cv2.INTER_AREA)

    def prepare(self, image: np.ndarray, camera: Camera | None, resize_max: int | None):
        """(working grayscale image, its camera, working / original scale in x) for one frame."""
        gray = to_grayscale(image)
        height, width = gray.shape
        camera = camera_for(camera, width, height)
        working = self.resize_to_working(gray, resize_max)
        scale_x, scale_y = working.shape[1] / width, working.shape[0] / height
        working_camera = camera.scaled(scale_x, scale_y) if camera is not None else None
        return working, working_camera, scale_x

    def warm_up(self, width: int, height: int) -> None:
        """Prepare for frames of this (original) size (XFeat creates its session here)."""
