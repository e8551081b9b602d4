"""kapture datasets (github.com/naver/kapture, format 1.1): cameras, rigs, trajectories, records.

A kapture folder (e.g. ``virtual_gallery/mapping``) holds ``sensors/sensors.txt``,
``sensors/trajectories.txt``, optionally ``sensors/rigs.txt``, ``sensors/records_camera.txt``
and the images under ``sensors/records_data/``. Conventions, as kapture states them:

* ``trajectories.txt`` poses are ``device_from_world`` (world-to-device); the device is a rig
  or a camera;
* ``rigs.txt`` poses are ``camera_from_rig``;

so a camera's pose is ``camera_from_world = camera_from_rig @ rig_from_world`` and hierloc's
``world_from_camera`` is its inverse. Camera parameters use COLMAP's models and pixel
convention, which hierloc shares.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..geometry import CAMERA_MODELS, Camera, invert_pose, pose_from_qt
from .inputs import UniqueKeys, inside_folder, quote, text_lines


class KaptureError(ValueError):
    """A kapture file is missing or malformed."""


class KaptureImage(NamedTuple):
    """One camera record with its pose; unpacks as ``build_map``'s ``(name, path, camera, pose)``."""

    name: str  # the record's image path, relative to records_data (unique in a kapture)
    path: Path
    camera: Camera
    world_from_camera: np.ndarray


def _rows(path: Path, min_fields: int):
    """(line number, fields) of a kapture CSV file, comments skipped, fields stripped."""
    if not path.is_file():
        raise KaptureError(f"{path}: missing")
    for number, line in text_lines(path, "kapture file", KaptureError):
        fields = [f.strip() for f in line.split(",")]
        if len(fields) < min_fields:
            raise KaptureError(f"{path}:{number}: expected at least {min_fields} comma-separated fields, got {len(fields)}")
        yield number, fields


def _pose(fields: list[str], where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in fields], dtype=np.float64)
    except ValueError:
        raise KaptureError(f"{where}: pose 'qw, qx, qy, qz, tx, ty, tz' is not numeric: {quote(fields)}") from None
    if len(values) != 7 or not np.isfinite(values).all() or np.abs(values[:4]).max() < 1e-9:
        raise KaptureError(f"{where}: pose must be 7 finite numbers with a non-zero quaternion, got {quote(fields)}")
    return pose_from_qt(values[:4], values[4:])


def read_sensors(path: Path) -> dict[str, Camera]:
    """Cameras of ``sensors.txt`` by sensor id (other sensor types, e.g. depth, are skipped)."""
    cameras = {}
    ids = UniqueKeys("sensor id", KaptureError)
    for number, fields in _rows(path, 3):
        sensor_id, sensor_type = fields[0], fields[2]
        ids.add(sensor_id, f"{path}:{number}")
        if sensor_type != "camera":
            continue
        where = f"{path}:{number}"
        if len(fields) < 6:
            raise KaptureError(f"{where}: camera needs 'MODEL, WIDTH, HEIGHT, PARAMS...'")
        model = fields[3]
        if model not in CAMERA_MODELS:
            raise KaptureError(f"{where}: camera model {model} is not supported (supported: {sorted(CAMERA_MODELS)})")
        try:
            cameras[sensor_id] = Camera(model, int(fields[4]), int(fields[5]), tuple(float(v) for v in fields[6:]))
        except ValueError as error:
            raise KaptureError(f"{where}: {error}") from None
    return cameras


def read_rigs(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """``{rig_id: {sensor_id: camera_from_rig}}``; empty when the file is absent."""
    rigs: dict[str, dict[str, np.ndarray]] = {}
    if not path.is_file():
        return rigs
    members = UniqueKeys("rig member (rig id, sensor id)", KaptureError)
    for number, fields in _rows(path, 9):
        members.add((fields[0], fields[1]), f"{path}:{number}")
        rigs.setdefault(fields[0], {})[fields[1]] = _pose(fields[2:9], f"{path}:{number}")
    return rigs


def read_trajectories(path: Path) -> dict[tuple[int, str], np.ndarray]:
    """``{(timestamp, device_id): device_from_world}``."""
    poses = {}
    keys = UniqueKeys("pose (timestamp, device id)", KaptureError)
    for number, fields in _rows(path, 9):
        try:
            timestamp = int(fields[0])
        except ValueError:
            raise KaptureError(f"{path}:{number}: timestamp {fields[0]!r} is not an integer") from None
        keys.add((timestamp, fields[1]), f"{path}:{number}")
        poses[(timestamp, fields[1])] = _pose(fields[2:9], f"{path}:{number}")
    return poses


def read_kapture(kapture_dir: str | os.PathLike, require_poses: bool = True) -> list[KaptureImage]:
    """Every camera record of a kapture folder with its intrinsics and ``world_from_camera``.

    A record's pose comes from the trajectory of its camera at that timestamp, or from its
    rig's trajectory composed with the rig calibration. Records without a pose raise (or, with
    ``require_poses=False``, are skipped). Image files are not opened here; a missing one fails
    when it is read (``features.read_image`` names it).
    """
    root = Path(kapture_dir)
    sensors_dir = root / "sensors"
    if not sensors_dir.is_dir():
        raise KaptureError(f"{root}: not a kapture folder (no sensors/ directory)")
    cameras = read_sensors(sensors_dir / "sensors.txt")
    rigs = read_rigs(sensors_dir / "rigs.txt")
    trajectories = read_trajectories(sensors_dir / "trajectories.txt")
    camera_rig = {sensor: (rig, pose) for rig, members in rigs.items() for sensor, pose in members.items()}
    records_file = sensors_dir / "records_camera.txt"
    images = []
    records, names = UniqueKeys("record (timestamp, sensor id)", KaptureError), UniqueKeys("image path", KaptureError)
    for number, fields in _rows(records_file, 3):
        where = f"{records_file}:{number}"
        try:
            timestamp = int(fields[0])
        except ValueError:
            raise KaptureError(f"{where}: timestamp {fields[0]!r} is not an integer") from None
        sensor_id, image_name = fields[1], fields[2]
        records.add((timestamp, sensor_id), where)
        names.add(image_name, where)
        try:
            image_path = inside_folder(sensors_dir / "records_data", image_name, "records_data")
        except ValueError as error:
            raise KaptureError(f"{where}: {error}") from None
        if sensor_id not in cameras:
            raise KaptureError(f"{where}: sensor {sensor_id!r} is not a camera in {sensors_dir / 'sensors.txt'}")
        camera_from_world = None
        if (timestamp, sensor_id) in trajectories:
            camera_from_world = trajectories[(timestamp, sensor_id)]
        elif sensor_id in camera_rig and (timestamp, camera_rig[sensor_id][0]) in trajectories:
            rig_id, camera_from_rig = camera_rig[sensor_id]
            camera_from_world = camera_from_rig @ trajectories[(timestamp, rig_id)]
        if camera_from_world is None:
            if require_poses:
                raise KaptureError(f"{where}: no pose for camera {sensor_id!r} at timestamp {timestamp} in trajectories.txt")
            continue
        images.append(KaptureImage(image_name, image_path, cameras[sensor_id], invert_pose(camera_from_world)))
    return images


def resolve_kapture_dir(path: str | os.PathLike, part: str = "mapping") -> Path:
    """``path`` itself when it is a kapture folder, else ``path/part`` (``mapping`` or ``query``)."""
    path = Path(path)
    if (path / "sensors").is_dir():
        return path
    if (path / part / "sensors").is_dir():
        return path / part
    raise KaptureError(f"{path}: neither it nor {path / part} is a kapture folder (no sensors/ directory)")
