"""Camera calibration files (``hierloc serve --calibration FILE``): OpenCV's YAML and ROS'.

Two layouts, one reader:

* OpenCV (``cv2.FileStorage``, the calibration tutorial): ``%YAML:1.0``, ``camera_matrix:
  !!opencv-matrix`` with ``rows``, ``cols``, ``dt``, ``data``; ``distortion_coefficients`` alike;
  ``image_width``, ``image_height``; the calibration sample adds ``fisheye_model: 1`` for a fisheye;
* ROS ``camera_calibration`` / CameraInfo: the same keys as plain YAML (``rows``, ``cols``,
  ``data``) and ``distortion_model`` (``plumb_bob``, ``rational_polynomial``, ``equidistant``).

The file is read as text and parsed with PyYAML's safe loader (no anchors or aliases, nested at
most 32 levels; OpenCV's ``!!opencv-matrix`` tags are dropped first: their mappings are plain YAML):
``cv2.FileStorage`` never sees it (it raised ``SystemError`` on deep nesting and ``cv2.error`` on
wrong types). The size is capped before reading (:data:`hierloc.formats.inputs.MAX_CALIBRATION_BYTES`), a
byte-order mark is dropped, a binary file (an image) or an XML file is refused by name.

Distortion: hierloc's OPENCV model is k1 k2 p1 p2. ``plumb_bob`` (and a missing model: OpenCV's
own) may carry k3 = 0; ``rational_polynomial`` (8 coefficients) is read only when k3..k6 are 0
(then it is the same model). Fisheye models (``equidistant``, ``fisheye``, ``kannala_brandt``,
``fisheye_model: 1``) and every other model are refused by name: reading them as plumb-bob gives
silently wrong intrinsics. Undistort such frames first (``cv2.fisheye.initUndistortRectifyMap``)
and give the undistorted camera.
"""

from __future__ import annotations

import math
import os
import re

import numpy as np

from ..geometry import Camera
from ..safe_yaml import YamlRefused, load_yaml
from .inputs import MAX_CALIBRATION_BYTES, check_camera, read_text

PLUMB_BOB = ("plumb_bob", "radtan", "radial-tangential", "opencv", "pinhole", "none", "")
FISHEYE = ("equidistant", "fisheye", "kannala_brandt", "kannala-brandt", "opencv_fisheye", "kb4")


def _parse(text: str, where: str, error) -> dict:
    head = text.lstrip()
    if head.startswith(("<?xml", "<opencv_storage")):
        raise error(f"{where}: an XML file; hierloc reads calibrations as YAML (OpenCV's or ROS'): write it with a .yaml name")
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines = lines[1:]  # OpenCV's "%YAML:1.0" is not a directive PyYAML reads
    text = re.sub(r"!!opencv-[\w-]+", "", "\n".join(lines))  # !!opencv-matrix, !!opencv-nd-matrix: plain mappings
    try:
        data = load_yaml(text)
    except YamlRefused as problem:
        raise error(f"{where}: not a YAML calibration ({problem})") from None
    if not isinstance(data, dict):
        raise error(f"{where}: not a calibration (expected a mapping with camera_matrix, got {type(data).__name__})")
    return data


def _number(value, where: str, error) -> float:
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise error(f"{where}: {value[:40]!r} is not a number") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise error(f"{where}: expected a finite number, got {str(value)[:40]!r}")
    return float(value)


def _matrix(data: dict, key: str, where: str, error) -> np.ndarray:
    """``key`` as a 2D array: ``{rows, cols, data}`` (OpenCV and ROS), a flat list or a nested list."""
    node = data[key]
    if isinstance(node, dict):
        rows, cols, values = node.get("rows"), node.get("cols"), node.get("data")
        for name, count in (("rows", rows), ("cols", cols)):
            if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count <= 64:
                raise error(f"{where}: {key}.{name} must be an integer in 0..64, got {str(count)[:40]!r}")
        if not isinstance(values, list):
            raise error(f"{where}: {key}.data must be a list of numbers, got {type(values).__name__}")
        if len(values) != rows * cols:
            raise error(f"{where}: {key} has {len(values)} values for {rows}x{cols}")
        return np.array([_number(v, f"{where}: {key}.data", error) for v in values]).reshape(rows, cols)
    if isinstance(node, list) and all(isinstance(row, list) for row in node) and node:
        if len({len(row) for row in node}) != 1 or len(node) > 64 or len(node[0]) > 64:
            raise error(f"{where}: {key} rows must all have the same length")
        return np.array([[_number(v, f"{where}: {key}", error) for v in row] for row in node])
    if isinstance(node, list) and len(node) <= 64:
        return np.array([_number(v, f"{where}: {key}", error) for v in node]).reshape(1, -1)
    raise error(f"{where}: {key} must be a matrix (rows, cols, data) or a list of numbers, got {type(node).__name__}")


def _integer(data: dict, key: str, where: str, error) -> int:
    value = data.get(key)
    if value is None:
        raise error(f"{where}: missing {key}")
    if isinstance(value, bool) or not isinstance(value, int):
        raise error(f"{where}: {key} must be an integer, got {str(value)[:40]!r}")
    return value


#: the largest distortion coefficient a calibration may have (real lenses: a few units)
MAX_DISTORTION_COEFFICIENT = 1000.0


def read_calibration(path: str | os.PathLike, error=ValueError) -> Camera:
    """A checked camera from an OpenCV or ROS YAML calibration; ``error`` (a ``ValueError``
    type) names the file and the problem for anything else."""
    where = str(path)
    data = _parse(read_text(path, "calibration file", MAX_CALIBRATION_BYTES, error), where, error)
    if "camera_matrix" not in data:
        raise error(f"{where}: missing camera_matrix (not an OpenCV or ROS calibration)")
    K = _matrix(data, "camera_matrix", where, error)
    if K.size == 9:
        K = K.reshape(3, 3)
    if K.shape != (3, 3) or abs(K[0, 1]) > 1e-9 or np.any(K[1, 0] != 0) or np.any(K[2] != [0, 0, 1]):
        raise error(f"{where}: camera_matrix must be 3x3 [[fx 0 cx] [0 fy cy] [0 0 1]], got {K.tolist()}")
    width, height = _integer(data, "image_width", where, error), _integer(data, "image_height", where, error)
    model = data.get("distortion_model", "")
    if model is None:
        model = ""
    if not isinstance(model, str):
        raise error(f"{where}: distortion_model must be a name, got {str(model)[:40]!r}")
    model = model.strip().lower()
    fisheye_flag = data.get("fisheye_model")
    if model in FISHEYE or (fisheye_flag not in (None, 0, False)):
        named = f"fisheye_model: {fisheye_flag}" if fisheye_flag not in (None, 0, False) else f"distortion_model {model!r}"
        raise error(
            f"{where}: {named} is a fisheye model, which hierloc "
            "does not implement (reading it as plumb_bob would give wrong intrinsics): undistort the frames first "
            "(cv2.fisheye.initUndistortRectifyMap) and give the undistorted camera"
        )
    if model not in PLUMB_BOB and model != "rational_polynomial":
        raise error(f"{where}: distortion_model {model!r} is not supported (hierloc reads plumb_bob: k1 k2 p1 p2)")
    distortion = _matrix(data, "distortion_coefficients", where, error).reshape(-1) if "distortion_coefficients" in data else np.zeros(4)
    if model == "rational_polynomial":
        if distortion.size != 8 or np.any(distortion[4:] != 0):
            raise error(
                f"{where}: distortion_model rational_polynomial with k3..k6 {distortion[4:].tolist()}: hierloc implements "
                "k1 k2 p1 p2 only (k3..k6 must be 0)"
            )
    elif distortion.size not in (0, 4, 5, 8, 12, 14) or np.any(distortion[4:] != 0):
        raise error(
            f"{where}: distortion_coefficients: hierloc supports k1 k2 p1 p2 (k3 and higher must be 0), "
            f"got {len(distortion)} values {distortion.tolist()[:14]}"
        )
    distortion = np.concatenate([distortion, np.zeros(4)])[:4]
    if np.abs(distortion).max() > MAX_DISTORTION_COEFFICIENT:  # a broken calibration: refused where it enters
        raise error(
            f"{where}: distortion_coefficients {distortion.tolist()}: absurd "
            f"(|k1 k2 p1 p2| <= {MAX_DISTORTION_COEFFICIENT:g} for a real lens)"
        )
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # OpenCV's principal point puts the top-left pixel's centre at (0, 0); hierloc's at (0.5, 0.5).
    params = (float(fx), float(fy), float(cx) + 0.5, float(cy) + 0.5)
    try:
        if np.any(distortion != 0):
            camera = Camera("OPENCV", width, height, params + tuple(float(d) for d in distortion))
        else:
            camera = Camera("PINHOLE", width, height, params)
    except ValueError as problem:
        raise error(f"{where}: {problem}") from None
    return check_camera(camera, where, error)
