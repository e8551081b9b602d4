"""COLMAP file formats: sparse models (text and binary) and ``database.db``.

A COLMAP model is a folder with ``cameras``, ``images`` and ``points3D`` as ``.txt`` or ``.bin``
(:func:`read_model` detects which). Poses in ``images`` are ``camera_from_world`` (qvec, tvec);
:meth:`ColmapImage.world_from_camera` converts to hierloc's convention (:mod:`hierloc.geometry`).
2D points in COLMAP (``images`` and the database's keypoints) already use hierloc's pixel
convention (centre of the top-left pixel at (0.5, 0.5)), so no offset is applied here.

Every reader fails with a :class:`ColmapError` naming the file (and the line, for text) and the
problem.
"""

from __future__ import annotations

import os
import sqlite3
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..atomic import write_bytes_atomic
from ..geometry import CAMERA_MODELS, Camera, invert_pose, pose_from_qt
from .inputs import UniqueKeys, numbered_lines, quote, text_lines


class ColmapError(ValueError):
    """A COLMAP/hloc file is missing or malformed."""


# COLMAP's model ids and parameter counts (src/colmap/sensor/models.h). hierloc's Camera
# understands a subset; the others are read and refused with their name.
COLMAP_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
}
MODEL_IDS = {name: model_id for model_id, (name, _) in COLMAP_MODELS.items()}


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray  # (w, x, y, z), camera_from_world
    tvec: np.ndarray  # camera_from_world
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # float64 Nx2, hierloc pixels
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # -1: none

    @property
    def camera_from_world(self) -> np.ndarray:
        return pose_from_qt(self.qvec, self.tvec)

    @property
    def world_from_camera(self) -> np.ndarray:
        return invert_pose(self.camera_from_world)


@dataclass
class ColmapPoint3D:
    id: int
    xyz: np.ndarray
    rgb: np.ndarray
    error: float
    image_ids: np.ndarray
    point2D_idxs: np.ndarray


@dataclass
class ColmapModel:
    cameras: dict[int, Camera]
    images: dict[int, ColmapImage]
    points3D: dict[int, ColmapPoint3D]
    path: Path | None = None


def _camera(model: str, width: int, height: int, params, where: str) -> Camera:
    if model not in CAMERA_MODELS:
        raise ColmapError(f"{where}: camera model {model} is not supported by hierloc (supported: {sorted(CAMERA_MODELS)})")
    try:
        return Camera(model, int(width), int(height), tuple(float(p) for p in params))
    except ValueError as error:
        raise ColmapError(f"{where}: {error}") from None


# --- text --------------------------------------------------------------------------------------
def _check_ids(where: str, **ids: int) -> None:
    """COLMAP's ids are unsigned 32-bit (cameras, images) or 64-bit (points; as int64 here)."""
    for name, value in ids.items():
        limit = 2**63 if name == "POINT3D_ID" else 2**32
        if not 0 <= value < limit:
            raise ColmapError(f"{where}: {name} {value} is out of range (0..{limit - 1})")


def data_lines(path: Path, what: str = "COLMAP text file"):
    """(line number, stripped text) of non-comment, non-empty lines (size-capped, UTF-8, not binary)."""
    yield from text_lines(path, what, ColmapError)


def read_cameras_text(path: str | os.PathLike) -> dict[int, Camera]:
    path = Path(path)
    cameras = {}
    ids = UniqueKeys("CAMERA_ID", ColmapError)
    for number, line in data_lines(path, "COLMAP cameras.txt"):
        fields = line.split()
        where = f"{path}:{number}"
        if len(fields) < 4:
            raise ColmapError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {quote(line)}")
        try:
            camera_id, width, height = int(fields[0]), int(fields[2]), int(fields[3])
            params = [float(v) for v in fields[4:]]
        except ValueError:
            raise ColmapError(f"{where}: not a number in {quote(line)}") from None
        _check_ids(where, CAMERA_ID=camera_id)
        ids.add(camera_id, where)
        cameras[camera_id] = _camera(fields[1], width, height, params, where)
    return cameras


def read_images_text(path: str | os.PathLike) -> dict[int, ColmapImage]:
    path = Path(path)
    images = {}
    lines = [line for _, line in numbered_lines(path, "COLMAP images.txt", ColmapError)]
    ids, names = UniqueKeys("IMAGE_ID", ColmapError), UniqueKeys("image NAME", ColmapError)
    number = 0
    while number < len(lines):
        line = lines[number].strip()
        number += 1
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{number}"
        fields = line.split()
        if len(fields) < 10:
            raise ColmapError(f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {quote(line)}")
        try:
            image_id = int(fields[0])
            qvec = np.array([float(v) for v in fields[1:5]])
            tvec = np.array([float(v) for v in fields[5:8]])
            camera_id = int(fields[8])
        except ValueError:
            raise ColmapError(f"{where}: not a number in {quote(line)}") from None
        if not (np.isfinite(qvec).all() and np.isfinite(tvec).all()) or np.abs(qvec).max() < 1e-9:
            raise ColmapError(f"{where}: pose is not finite or the quaternion is zero")
        # Image names may contain spaces: everything after CAMERA_ID.
        name = line.split(None, 9)[9]
        _check_ids(where, IMAGE_ID=image_id, CAMERA_ID=camera_id)
        ids.add(image_id, where)
        names.add(name, where)
        # The POINTS2D line follows unconditionally (it is empty when the image has none), as
        # COLMAP's own reader does.
        points_line = lines[number].strip() if number < len(lines) else ""
        number += 1
        values = points_line.split()
        if len(values) % 3:
            raise ColmapError(f"{path}:{number}: POINTS2D must be triples (X Y POINT3D_ID), got {len(values)} values")
        try:
            table = np.array(values, dtype=np.float64).reshape(-1, 3)
        except ValueError:
            raise ColmapError(f"{path}:{number}: not a number in the POINTS2D line") from None
        ids_2d = table[:, 2]
        if not np.isfinite(table).all() or np.any(ids_2d != np.round(ids_2d)) or np.any(ids_2d < -1) or np.any(ids_2d >= 2**63):
            raise ColmapError(f"{path}:{number}: POINTS2D must be finite X Y and integer POINT3D_IDs (-1: none)")
        images[image_id] = ColmapImage(image_id, qvec, tvec, camera_id, name, table[:, :2].copy(), table[:, 2].astype(np.int64))
    return images


def read_points3D_text(path: str | os.PathLike) -> dict[int, ColmapPoint3D]:
    path = Path(path)
    points = {}
    ids = UniqueKeys("POINT3D_ID", ColmapError)
    for number, line in data_lines(path, "COLMAP points3D.txt"):
        fields = line.split()
        where = f"{path}:{number}"
        if len(fields) < 8 or (len(fields) - 8) % 2:
            raise ColmapError(f"{where}: expected 'POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...', got {len(fields)} fields")
        try:
            point_id = int(fields[0])
            xyz = np.array([float(v) for v in fields[1:4]])
            rgb = [int(v) for v in fields[4:7]]
            error = float(fields[7])
            track = np.array([int(v) for v in fields[8:]], dtype=np.int64).reshape(-1, 2)
        except (ValueError, OverflowError):
            raise ColmapError(f"{where}: not a number (or out of range) in {quote(line)}") from None
        _check_ids(where, POINT3D_ID=point_id)
        if len(track) and not (track[:, 0].min() >= 0 and track[:, 0].max() < 2**32 and track[:, 1].min() >= 0):
            raise ColmapError(f"{where}: TRACK IMAGE_IDs and POINT2D_IDXs must be >= 0 (image ids < 2^32)")
        if not all(0 <= c <= 255 for c in rgb):
            raise ColmapError(f"{where}: R G B must be in 0..255, got {rgb}")
        rgb = np.array(rgb, dtype=np.uint8)
        if not np.isfinite(xyz).all():
            raise ColmapError(f"{where}: non-finite coordinates")
        ids.add(point_id, where)
        points[point_id] = ColmapPoint3D(point_id, xyz, rgb, error, track[:, 0].copy(), track[:, 1].copy())
    return points


def write_cameras_text(cameras: dict[int, Camera], path: Path) -> None:
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for camera_id, camera in sorted(cameras.items()):
        lines.append(" ".join([str(camera_id), camera.model, str(camera.width), str(camera.height)] + [repr(p) for p in camera.params]))
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())


def write_images_text(images: dict[int, ColmapImage], path: Path) -> None:
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
    ]
    for image_id, image in sorted(images.items()):
        pose = " ".join(repr(float(v)) for v in list(image.qvec) + list(image.tvec))
        lines.append(f"{image_id} {pose} {image.camera_id} {image.name}")
        lines.append(" ".join(f"{float(x)!r} {float(y)!r} {int(p)}" for (x, y), p in zip(image.xys, image.point3D_ids)))
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())


def write_points3D_text(points: dict[int, ColmapPoint3D], path: Path) -> None:
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
    ]
    for point_id, p in sorted(points.items()):
        track = " ".join(f"{int(i)} {int(k)}" for i, k in zip(p.image_ids, p.point2D_idxs))
        head = " ".join([str(point_id)] + [repr(float(v)) for v in p.xyz] + [str(int(c)) for c in p.rgb] + [repr(float(p.error))])
        lines.append(f"{head} {track}".rstrip())
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())


# --- binary ------------------------------------------------------------------------------------
class _Reader:
    """Little-endian struct reader that names the file and offset when the data runs out."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.offset = 0

    def read(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.offset + size > len(self.data):
            raise ColmapError(f"{self.path}: truncated at byte {self.offset} (needs {size} more bytes, file has {len(self.data)})")
        values = struct.unpack_from("<" + fmt, self.data, self.offset)
        self.offset += size
        return values

    def array(self, dtype, count: int) -> np.ndarray:
        dtype = np.dtype(dtype).newbyteorder("<")
        size = dtype.itemsize * count
        if count < 0 or self.offset + size > len(self.data):
            raise ColmapError(f"{self.path}: truncated at byte {self.offset} (an array of {count} {dtype} runs past the end)")
        values = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.offset)
        self.offset += size
        return values

    def string(self) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise ColmapError(f"{self.path}: truncated at byte {self.offset} (unterminated image name)")
        text = self.data[self.offset : end].decode("utf-8", errors="replace")
        self.offset = end + 1
        return text

    def done(self) -> None:
        if self.offset != len(self.data):
            raise ColmapError(f"{self.path}: {len(self.data) - self.offset} unexpected trailing bytes after the last record")


def read_cameras_binary(path: str | os.PathLike) -> dict[int, Camera]:
    reader = _Reader(Path(path))
    cameras = {}
    ids = UniqueKeys("camera id", ColmapError)
    (count,) = reader.read("Q")
    for index in range(count):
        camera_id, model_id, width, height = reader.read("iiQQ")
        ids.add(camera_id, f"{path}: record {index}")
        if model_id not in COLMAP_MODELS:
            raise ColmapError(f"{path}: camera {camera_id} (record {index}) has unknown model id {model_id}")
        model, num_params = COLMAP_MODELS[model_id]
        params = reader.read("d" * num_params)
        cameras[camera_id] = _camera(model, width, height, params, f"{path}: camera {camera_id}")
    reader.done()
    return cameras


def read_images_binary(path: str | os.PathLike) -> dict[int, ColmapImage]:
    reader = _Reader(Path(path))
    images = {}
    ids, names = UniqueKeys("image id", ColmapError), UniqueKeys("image name", ColmapError)
    (count,) = reader.read("Q")
    for index in range(count):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = reader.read("idddddddi")
        name = reader.string()
        ids.add(image_id, f"{path}: record {index}")
        names.add(name, f"{path}: record {index}")
        (num_points,) = reader.read("Q")
        table = reader.array([("x", "<f8"), ("y", "<f8"), ("id", "<i8")], num_points)
        qvec = np.array([qw, qx, qy, qz])
        if not np.isfinite([qw, qx, qy, qz, tx, ty, tz]).all() or np.abs(qvec).max() < 1e-9:
            raise ColmapError(f"{path}: image {image_id} ({name}): pose is not finite or the quaternion is zero")
        xys = np.stack([table["x"], table["y"]], axis=1).astype(np.float64)
        images[image_id] = ColmapImage(image_id, qvec, np.array([tx, ty, tz]), camera_id, name, xys, table["id"].astype(np.int64))
    reader.done()
    return images


def read_points3D_binary(path: str | os.PathLike) -> dict[int, ColmapPoint3D]:
    reader = _Reader(Path(path))
    points = {}
    ids = UniqueKeys("point id", ColmapError)
    (count,) = reader.read("Q")
    for index in range(count):
        point_id, x, y, z, r, g, b, error, track_length = reader.read("QdddBBBdQ")
        ids.add(point_id, f"{path}: record {index}")
        track = reader.array("<i4", 2 * track_length).reshape(-1, 2).astype(np.int64)
        xyz = np.array([x, y, z])
        if not np.isfinite(xyz).all():
            raise ColmapError(f"{path}: point {point_id} has non-finite coordinates")
        points[point_id] = ColmapPoint3D(point_id, xyz, np.array([r, g, b], dtype=np.uint8), error, track[:, 0].copy(), track[:, 1].copy())
    reader.done()
    return points


def write_cameras_binary(cameras: dict[int, Camera], path: Path) -> None:
    parts = [struct.pack("<Q", len(cameras))]
    for camera_id, camera in sorted(cameras.items()):
        parts.append(struct.pack("<iiQQ", camera_id, MODEL_IDS[camera.model], camera.width, camera.height))
        parts.append(struct.pack("<" + "d" * len(camera.params), *camera.params))
    write_bytes_atomic(path, b"".join(parts))


def write_images_binary(images: dict[int, ColmapImage], path: Path) -> None:
    parts = [struct.pack("<Q", len(images))]
    for image_id, image in sorted(images.items()):
        parts.append(struct.pack("<idddddddi", image_id, *map(float, image.qvec), *map(float, image.tvec), image.camera_id))
        parts.append(image.name.encode() + b"\0")
        table = np.zeros(len(image.xys), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        table["x"], table["y"], table["id"] = image.xys[:, 0], image.xys[:, 1], image.point3D_ids
        parts.append(struct.pack("<Q", len(table)) + table.tobytes())
    write_bytes_atomic(path, b"".join(parts))


def write_points3D_binary(points: dict[int, ColmapPoint3D], path: Path) -> None:
    parts = [struct.pack("<Q", len(points))]
    for point_id, p in sorted(points.items()):
        parts.append(struct.pack("<QdddBBBdQ", point_id, *map(float, p.xyz), *map(int, p.rgb), float(p.error), len(p.image_ids)))
        parts.append(np.stack([p.image_ids, p.point2D_idxs], axis=1).astype("<i4").tobytes())
    write_bytes_atomic(path, b"".join(parts))


# --- models ------------------------------------------------------------------------------------
def detect_model_format(path: str | os.PathLike) -> str:
    """``".bin"`` or ``".txt"``: which complete model is in the folder (binary first, as COLMAP)."""
    path = Path(path)
    for ext in (".bin", ".txt"):
        if all((path / f"{name}{ext}").is_file() for name in ("cameras", "images", "points3D")):
            return ext
    if not path.is_dir():
        raise ColmapError(f"{path}: no such model folder")
    present = sorted(p.name for p in path.iterdir())
    raise ColmapError(f"{path}: no COLMAP model here (need cameras, images, points3D as .bin or .txt; found {present[:10]})")


def read_model(path: str | os.PathLike, ext: str | None = None) -> ColmapModel:
    """Read a COLMAP sparse model from a folder, text or binary."""
    path = Path(path)
    ext = ext or detect_model_format(path)
    if ext == ".bin":
        cameras = read_cameras_binary(path / "cameras.bin")
        images = read_images_binary(path / "images.bin")
        points = read_points3D_binary(path / "points3D.bin")
    elif ext == ".txt":
        cameras = read_cameras_text(path / "cameras.txt")
        images = read_images_text(path / "images.txt")
        points = read_points3D_text(path / "points3D.txt")
    else:
        raise ValueError(f"model extension must be .bin or .txt, got {ext!r}")
    images_file = path / f"images{ext}"
    for image in images.values():
        if image.camera_id not in cameras:
            raise ColmapError(
                f"{images_file}: image {image.id} ({image.name}) refers to camera {image.camera_id}, which cameras{ext} lacks"
            )
    if points:
        observed = np.concatenate([p.image_ids for p in points.values()])
        unknown = ~np.isin(observed, np.fromiter(images, dtype=np.int64, count=len(images)))
        if unknown.any():
            owner = next(p.id for p in points.values() if not np.isin(p.image_ids, list(images)).all())
            raise ColmapError(
                f"{path / f'points3D{ext}'}: point {owner} is observed by image {int(observed[unknown][0])}, which images{ext} lacks"
            )
    return ColmapModel(cameras, images, points, path)


def write_model(model: ColmapModel, path: str | os.PathLike, ext: str = ".txt") -> Path:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if ext == ".txt":
        write_cameras_text(model.cameras, path / "cameras.txt")
        write_images_text(model.images, path / "images.txt")
        write_points3D_text(model.points3D, path / "points3D.txt")
    elif ext == ".bin":
        write_cameras_binary(model.cameras, path / "cameras.bin")
        write_images_binary(model.images, path / "images.bin")
        write_points3D_binary(model.points3D, path / "points3D.bin")
    else:
        raise ValueError(f"model extension must be .bin or .txt, got {ext!r}")
    return path


# --- database.db -------------------------------------------------------------------------------
@dataclass
class DatabaseImage:
    id: int
    name: str
    camera_id: int
    keypoints: np.ndarray  # float64 Nx2, hierloc pixels (COLMAP's convention is the same)
    descriptors: np.ndarray  # uint8 Nx128
    scales: np.ndarray | None = None  # float64 N, COLMAP's keypoint scale (SIFT sigma); NaN: unknown

    @property
    def sizes(self) -> np.ndarray:
        """OpenCV ``KeyPoint.size`` (a diameter, 2 sigma for SIFT); 12 px where the scale is unknown."""
        if self.scales is None:
            return np.full(len(self.keypoints), DEFAULT_KEYPOINT_SIZE)
        return np.where(np.isfinite(self.scales), 2.0 * self.scales, DEFAULT_KEYPOINT_SIZE)


DEFAULT_KEYPOINT_SIZE = 12.0


def _keypoint_scales(keypoints: np.ndarray) -> np.ndarray:
    # COLMAP's FeatureKeypoint::ComputeScale: the mean norm of the affine shape's columns.
    if keypoints.shape[1] == 4:
        return keypoints[:, 2].astype(np.float64)
    if keypoints.shape[1] == 6:
        a11, a12, a21, a22 = (keypoints[:, c].astype(np.float64) for c in range(2, 6))
        return 0.5 * (np.hypot(a11, a21) + np.hypot(a12, a22))
    return np.full(len(keypoints), np.nan)


def read_database(path: str | os.PathLike) -> tuple[dict[int, Camera], dict[str, DatabaseImage]]:
    """Cameras and per-image keypoints/descriptors from COLMAP's SQLite ``database.db``.

    Keypoints are float32 rows of 2 (x, y), 4 (x, y, scale, orientation) or 6 (x, y, affine
    a11 a12 a21 a22) columns; only x, y are kept. Descriptors are uint8 rows of 128.
    """
    path = Path(path)
    if not path.is_file():
        raise ColmapError(f"{path}: database not found")
    try:
        connection = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    except sqlite3.Error as error:
        raise ColmapError(f"{path}: cannot open as SQLite ({error})") from None
    try:
        cameras = {}
        for camera_id, model_id, width, height, params in connection.execute("SELECT camera_id, model, width, height, params FROM cameras"):
            if model_id not in COLMAP_MODELS:
                raise ColmapError(f"{path}: table cameras: camera {camera_id} has unknown model id {model_id}")
            model, num_params = COLMAP_MODELS[model_id]
            values = np.frombuffer(params, dtype="<f8")
            if len(values) != num_params:
                raise ColmapError(f"{path}: table cameras: camera {camera_id} ({model}) has {len(values)} params, expected {num_params}")
            cameras[camera_id] = _camera(model, width, height, values, f"{path}: table cameras, camera {camera_id}")
        keypoints = {
            image_id: _blob(path, "keypoints", image_id, rows, cols, data, np.float32, (2, 4, 6))
            for image_id, rows, cols, data in connection.execute("SELECT image_id, rows, cols, data FROM keypoints")
        }
        descriptors = {
            image_id: _blob(path, "descriptors", image_id, rows, cols, data, np.uint8, (128,))
            for image_id, rows, cols, data in connection.execute("SELECT image_id, rows, cols, data FROM descriptors")
        }
        images = {}
        ids, names = UniqueKeys("image_id", ColmapError), UniqueKeys("image name", ColmapError)
        for image_id, name, camera_id in connection.execute("SELECT image_id, name, camera_id FROM images"):
            ids.add(image_id, f"{path}: table images")
            names.add(name, f"{path}: table images, image {image_id}")
            kp = keypoints.get(image_id, np.zeros((0, 2), dtype=np.float32))
            desc = descriptors.get(image_id, np.zeros((0, 128), dtype=np.uint8))
            if len(kp) != len(desc):
                raise ColmapError(f"{path}: image {image_id} ({name}) has {len(kp)} keypoints but {len(desc)} descriptors")
            images[name] = DatabaseImage(
                image_id, name, camera_id, kp[:, :2].astype(np.float64), np.ascontiguousarray(desc), _keypoint_scales(kp)
            )
    except sqlite3.DatabaseError as error:
        raise ColmapError(f"{path}: not a COLMAP database ({error})") from None
    finally:
        connection.close()
    return cameras, images


def _blob(path: Path, table: str, image_id: int, rows: int, cols: int, data, dtype, allowed_cols) -> np.ndarray:
    if rows == 0:
        return np.zeros((0, allowed_cols[0]), dtype=dtype)
    if cols not in allowed_cols:
        raise ColmapError(f"{path}: table {table}: image {image_id} has {cols} columns, expected one of {allowed_cols}")
    expected = rows * cols * np.dtype(dtype).itemsize
    if data is None or len(data) != expected:
        raise ColmapError(
            f"{path}: table {table}: image {image_id} blob is {0 if data is None else len(data)} bytes, "
            f"expected {expected} ({rows}x{cols} {np.dtype(dtype)})"
        )
    return np.frombuffer(data, dtype=dtype).reshape(rows, cols)


_DATABASE_SCHEMA = """
CREATE TABLE IF NOT EXISTS cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    model INTEGER NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB,
    prior_focal_length INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    name TEXT NOT NULL UNIQUE, camera_id INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS keypoints (image_id INTEGER PRIMARY KEY NOT NULL,
    rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
CREATE TABLE IF NOT EXISTS descriptors (image_id INTEGER PRIMARY KEY NOT NULL,
    rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
"""


def write_database(path: str | os.PathLike, cameras: dict[int, Camera], images: list[DatabaseImage]) -> Path:
    """A minimal COLMAP database (COLMAP's tables and columns hierloc reads), for tests and export."""
    path = Path(path)
    if path.exists():
        path.unlink()
    connection = sqlite3.connect(path)
    try:
        connection.executescript(_DATABASE_SCHEMA)
        for camera_id, camera in cameras.items():
            connection.execute(
                "INSERT INTO cameras VALUES (?, ?, ?, ?, ?, ?)",
                (camera_id, MODEL_IDS[camera.model], camera.width, camera.height, np.asarray(camera.params, "<f8").tobytes(), 1),
            )
        for image in images:
            connection.execute("INSERT INTO images VALUES (?, ?, ?)", (image.id, image.name, image.camera_id))
            kp = np.asarray(image.keypoints, dtype=np.float64)[:, :2]
            if image.scales is not None:
                # COLMAP's 4-column form: x, y, scale, orientation.
                kp = np.column_stack([kp, image.scales, np.zeros(len(kp))])
            kp = np.ascontiguousarray(kp, dtype="<f4")
            desc = np.ascontiguousarray(image.descriptors, dtype=np.uint8)
            connection.execute("INSERT INTO keypoints VALUES (?, ?, ?, ?)", (image.id, *kp.shape, kp.tobytes()))
            connection.execute("INSERT INTO descriptors VALUES (?, ?, ?, ?)", (image.id, *desc.shape, desc.tobytes()))
        connection.commit()
    finally:
        connection.close()
    return path
