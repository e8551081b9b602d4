"""The camera's intrinsics from the command line (``--camera "PINHOLE W H fx fy cx cy"`` or
``--calibration FILE``), checked; shared by the service and map building, which need none of the
frame sources (:mod:`hierloc.serve.sources` re-exports these names)."""

from __future__ import annotations

import os

import numpy as np

from ..geometry import Camera
from . import inputs


class SourceError(ValueError):
    """A ``--source``, ``--camera`` or ``--calibration`` that cannot be used."""


def load_calibration(path: str | os.PathLike) -> Camera:
    """A camera from an OpenCV or ROS YAML calibration (:mod:`hierloc.formats.calibration`: size-capped,
    parsed safely, the distortion model read; fisheye and other models refused by name)."""
    from .calibration import read_calibration

    return read_calibration(path, SourceError)


def check_camera(camera: Camera, where: str) -> None:
    """:func:`hierloc.formats.inputs.check_camera`, raising :class:`SourceError`."""
    inputs.check_camera(camera, where, SourceError)


def camera_from_args(camera: str | None, calibration: str | None) -> Camera:
    if bool(camera) == bool(calibration):
        raise SourceError('give the intrinsics once: --camera "PINHOLE W H fx fy cx cy" or --calibration FILE')
    if calibration:
        return load_calibration(calibration)
    try:
        result = Camera.from_string(camera)
    except ValueError as error:
        raise SourceError(f"--camera: {error}") from None
    check_camera(result, "--camera")
    return result


def frame_problem(image: np.ndarray, camera: Camera | None, max_pixels: int | None = None) -> str:
    """Why a frame cannot be localized with these intrinsics ("" when it can): :func:`hierloc.formats.inputs.frame_problem`."""
    return inputs.frame_problem(image, camera, max_pixels)
