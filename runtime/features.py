"""Local features: SIFT (OpenCV) on a grayscale image at the profile's working resolution.

Used both when a map is built and for every query, so that both sides see the same detector.
Keypoints are returned in hierloc pixels (see :mod:`hierloc.geometry`) of the *resized* image,
with the camera scaled to match.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import FeaturesConfig
from .geometry import Camera, opencv_to_pixel


@dataclass
class Features:
    keypoints: np.ndarray  # float64 Nx2, hierloc pixels in the working image
    descriptors: np.ndarray  # uint8 Nx128
    scales: np.ndarray  # float32 N, keypoint size in working pixels
    camera: Camera  # intrinsics of the working image
    scale: float  # working size / original size

    def __len__(self) -> int:
        return len(self.keypoints)


def to_grayscale(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif image.ndim == 3 and image.shape[2] == 1:
        gray = image[:, :, 0]
    else:
        raise ValueError(f"expected a grayscale or BGR image, got an array of shape {image.shape}")
    if gray.dtype != np.uint8:
        if gray.dtype.kind == "f":
            gray = np.clip(gray * (255.0 if gray.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        else:
            gray = np.clip(gray, 0, 255).astype(np.uint8)
    return gray


# Image files hierloc reads (replay, the service, distillation): the formats OpenCV decodes in
# every wheel and cameras write; a file of another suffix is not taken for an image.
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".pnm", ".bmp", ".tif", ".tiff", ".webp"})


def read_image(path) -> np.ndarray:
    """Read an image file as grayscale uint8, with an error naming the file."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"{path}: cannot read image (missing, truncated or not an image)")
    return image


class SiftExtractor:
    """One SIFT detector, created once and reused for every image."""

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

    def working_scale(self, width: int, height: int) -> float:
        longest = max(width, height)
        return min(1.0, self.config.resize_max / longest)

    def resize_to_working(self, image: np.ndarray) -> np.ndarray:
        """The image at the working resolution (longer side at most ``resize_max``, INTER_AREA),
        or the image itself. The one resize rule: map building and the FREAK baseline call it
        so that FREAK sees the very image SIFT saw."""
        height, width = image.shape[:2]
        scale = self.working_scale(width, height)
        if scale >= 1.0:
            return image
        size = (int(round(width * scale)), int(round(height * scale)))
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA)

    def __call__(self, image: np.ndarray, camera: Camera | None = None) -> Features:
        gray = to_grayscale(image)
        height, width = gray.shape
        if camera is not None and (camera.width, camera.height) != (width, height):
            # The camera may describe the original image while the frame arrives resized.
            camera = camera.scaled(width / camera.width, height / camera.height)
        gray = self.resize_to_working(gray)
        scale_x, scale_y = gray.shape[1] / width, gray.shape[0] / height
        keypoints, descriptors = self._sift.detectAndCompute(gray, None)
        if descriptors is None or len(keypoints) == 0:
            xy = np.zeros((0, 2), dtype=np.float64)
            descriptors = np.zeros((0, 128), dtype=np.uint8)
            sizes = np.zeros(0, dtype=np.float32)
        else:
            keypoints = keypoints[: self.config.max_keypoints]
            descriptors = descriptors[: self.config.max_keypoints]
            xy = opencv_to_pixel(np.array([k.pt for k in keypoints], dtype=np.float64))
            sizes = np.array([k.size for k in keypoints], dtype=np.float32)
            if descriptors.dtype != np.uint8:
                descriptors = np.clip(descriptors, 0, 255).astype(np.uint8)
            if self.config.root_sift:
                descriptors = root_sift(descriptors)
        working_camera = camera.scaled(scale_x, scale_y) if camera is not None else None
        return Features(xy, np.ascontiguousarray(descriptors), sizes, working_camera, scale_x)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012), requantised to uint8."""
    d = descriptors.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    d = np.sqrt(d)
    return np.clip(np.round(d * 512.0), 0, 255).astype(np.uint8)


# Feature settings a map's point descriptors depend on, checked when a map is loaded for
# localization (see check_feature_settings). Each setting, and why it is or is not checked:
# - root_sift: checked. RootSIFT and SIFT descriptors live in different spaces; L2 distances and
#   the ratio test between them mean nothing, so matching would silently degrade.
# - resize_max: not checked. SIFT descriptors are scale-normalised, and a map may be built at
#   another resolution on purpose (the profile's build.resize_max); only keypoint scales differ.
# - max_keypoints, contrast_threshold, edge_threshold: not checked. They choose which keypoints
#   are found, not how a keypoint is described.
DESCRIPTOR_SETTINGS = ("root_sift",)


def check_feature_settings(map, config: FeaturesConfig) -> None:
    """Refuse (``ValueError`` naming both values) a profile whose descriptor settings differ from
    those the map was built with (``metadata.build.features``; maps that do not record them, e.g.
    synthetic ones, are not checked)."""
    recorded = ((getattr(map, "metadata", None) or {}).get("build") or {}).get("features")
    if not isinstance(recorded, dict):
        return
    where = f"map {map.path}" if getattr(map, "path", None) else "the map"
    for name in DESCRIPTOR_SETTINGS:
        if name in recorded and recorded[name] != getattr(config, name):
            raise ValueError(
                f"{where} was built with features.{name} = {recorded[name]!r} but the profile has "
                f"features.{name} = {getattr(config, name)!r}: its point descriptors cannot be matched; "
                "use a profile with the map's setting or rebuild the map with this profile"
            )
