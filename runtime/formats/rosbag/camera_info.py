"""``sensor_msgs/CameraInfo``: the default topic beside an image topic, the matrices, and the
:class:`Undistorter` (OpenCV maps once per camera; the undistorted image's pinhole camera)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ...geometry import Camera
from ..bagscan import BagError


def default_camera_info_topic(image_topic: str) -> str:
    """``/cam/image_raw`` and ``/cam/image_raw/compressed`` -> ``/cam/camera_info`` (ROS' naming)."""
    topic = image_topic.rstrip("/")
    if topic.endswith("/compressed"):
        topic = topic[: -len("/compressed")]
    parent = topic.rsplit("/", 1)[0]
    return f"{parent}/camera_info"


# --- intrinsics ----------------------------------------------------------------------------------
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")


@dataclass
class Undistorter:
    """One camera's undistortion, its OpenCV maps computed once: ``camera`` is the undistorted image's
    (hierloc pixels); ``maps`` is None for a camera without distortion (images pass untouched)."""

    camera: Camera
    maps: tuple[np.ndarray, np.ndarray] | None = None
    source: dict = field(default_factory=dict)  # the camera_info's K, D, model (for the map's metadata)

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        if self.maps is None:
            return gray
        return cv2.remap(gray, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def info_matrices(info) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """K, D, R, P of a CameraInfo (ROS 2 names them k, d, r, p; ROS 1 K, D, R, P)."""

    def get(name):
        return np.asarray(getattr(info, name) if hasattr(info, name) else getattr(info, name.upper()), dtype=np.float64)

    return get("k").reshape(3, 3), get("d").reshape(-1), get("r").reshape(3, 3), get("p").reshape(3, 4)


#: the largest distortion coefficient a camera_info may have: real lenses (plumb_bob, rational,
#: fisheye) stay within a few units; 1e3 and more is a broken calibration or a hostile message
MAX_DISTORTION_COEFFICIENT = 1000.0


#: the least share of the undistorted image whose pixels come from inside the camera's image
MIN_UNDISTORTED_COVERAGE = 0.5


def _map_coverage(map_xy: np.ndarray, width: int, height: int) -> float:
    """The share of an undistortion map's pixels (CV_16SC2: x, y) that sample inside the image."""
    x, y = map_xy[..., 0], map_xy[..., 1]
    return float(np.mean((x >= 0) & (x < width) & (y >= 0) & (y < height)))


def undistorter_from_camera_info(info, where: str) -> Undistorter:
    """The undistortion of a ``sensor_msgs/CameraInfo``; an error names the topic and the problem."""
    width, height = int(info.width), int(info.height)
    try:
        K, D, R, P = info_matrices(info)
    except ValueError as error:
        raise BagError(f"{where}: camera_info K, R or P has the wrong size ({error})") from None
    model = str(info.distortion_model)
    if width <= 0 or height <= 0:
        raise BagError(f"{where}: camera_info has no image size ({width}x{height})")
    for name, matrix in (("K", K), ("D", D), ("R", R), ("P", P)):
        if not np.isfinite(matrix).all():
            raise BagError(f"{where}: camera_info {name} is not finite: {matrix.tolist()}; refused (a NaN camera is no camera)")
    if D.size and np.abs(D).max() > MAX_DISTORTION_COEFFICIENT:
        raise BagError(
            f"{where}: camera_info distortion coefficient {float(D[np.abs(D).argmax()]):g} is absurd "
            f"(|D| <= {MAX_DISTORTION_COEFFICIENT:g} for a real lens); refused"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0) or abs(K[0, 1]) > 1e-9 or np.any(K[2] != [0, 0, 1]):
        raise BagError(f"{where}: camera_info K is not [[fx 0 cx] [0 fy cy] [0 0 1]] with fx, fy > 0: {K.tolist()}")
    if int(getattr(info, "binning_x", 0)) > 1 or int(getattr(info, "binning_y", 0)) > 1:
        raise BagError(f"{where}: camera_info with binning is not supported (binning {info.binning_x}x{info.binning_y})")
    distorted = bool(np.any(D != 0))
    if distorted and model not in DISTORTION_MODELS:
        raise BagError(f"{where}: distortion model {model!r} is not supported (supported: {', '.join(DISTORTION_MODELS)})")
    expected = {"plumb_bob": (4, 5), "rational_polynomial": (8,), "equidistant": (4,)}
    if distorted and D.size not in expected[model]:
        raise BagError(f"{where}: {model} takes {' or '.join(map(str, expected[model]))} coefficients, camera_info has {D.size}")
    # The undistorted image's camera: P (what image_proc's image_rect has) for a monocular camera.
    new_K = P[:, :3].copy() if np.allclose(R, np.eye(3), atol=1e-9) and P[0, 0] > 0 and P[1, 1] > 0 else K.copy()
    maps = None
    if distorted:
        if model == "equidistant":
            maps = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), new_K, (width, height), cv2.CV_16SC2)
        else:
            maps = cv2.initUndistortRectifyMap(K, D, None, new_K, (width, height), cv2.CV_16SC2)
        coverage = _map_coverage(maps[0], width, height)
        if coverage < MIN_UNDISTORTED_COVERAGE:
            raise BagError(
                f"{where}: camera_info distortion {model} {D.tolist()} maps {100 * coverage:.0f}% of the undistorted image inside "
                f"the camera's (at least {100 * MIN_UNDISTORTED_COVERAGE:.0f}% for a real lens); refused as absurd"
            )
    else:
        new_K = K
    # ROS (OpenCV) pixel centres: the top-left pixel's at 0; hierloc's (COLMAP's) at 0.5.
    params = (float(new_K[0, 0]), float(new_K[1, 1]), float(new_K[0, 2]) + 0.5, float(new_K[1, 2]) + 0.5)
    camera = Camera("PINHOLE", width, height, params)
    return Undistorter(camera, maps, {"model": model, "K": K.tolist(), "D": D.tolist(), "P": P.tolist(), "width": width, "height": height})
