"""hloc query lists: ``queries_with_intrinsics.txt`` (name and camera per line) and
``queries_gt.txt`` (name and ``camera_from_world`` as ``QW QX QY QZ TX TY TZ`` per line).

One reader and one writer for each; the shared datasets, the synthetic scene, replay and the
benchmarks all go through them. Errors are :class:`~hierloc.formats.colmap.ColmapError` (a
``ValueError``) naming the file and the line.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import write_bytes_atomic
from ..geometry import Camera, invert_pose, pose_from_qt, rotmat_to_qvec
from .colmap import ColmapError
from .inputs import UniqueKeys, quote, text_lines


def load_dataset_queries(dataset_dir: str | os.PathLike) -> list[tuple[str, Camera]]:
    """``[(name, Camera)]`` from ``queries_with_intrinsics.txt`` (a dataset folder or the file)."""
    path = Path(dataset_dir)
    if path.is_dir():
        path = path / "queries_with_intrinsics.txt"
    if not path.is_file():
        raise ColmapError(f"{path}: query list not found")
    queries = []
    names = UniqueKeys("query name", ColmapError)
    for number, line in text_lines(path, "query list", ColmapError):
        fields = line.split()
        if len(fields) < 4:
            raise ColmapError(f"{path}:{number}: expected 'NAME MODEL WIDTH HEIGHT PARAMS...', got {quote(line)}")
        try:
            camera = Camera.from_string(" ".join(fields[1:]))
        except ValueError as error:
            raise ColmapError(f"{path}:{number}: {error}") from None
        names.add(fields[0], f"{path}:{number}")
        queries.append((fields[0], camera))
    return queries


def load_queries_gt(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{name: world_from_camera}`` from ``queries_gt.txt`` (the file stores camera_from_world)."""
    path = Path(path)
    if path.is_dir():
        path = path / "queries_gt.txt"
    if not path.is_file():
        raise ColmapError(f"{path}: ground-truth file not found")
    poses = {}
    names = UniqueKeys("query name", ColmapError)
    for number, line in text_lines(path, "ground-truth file", ColmapError):
        fields = line.split()
        if len(fields) != 8:
            raise ColmapError(f"{path}:{number}: expected 'NAME QW QX QY QZ TX TY TZ', got {len(fields)} fields")
        try:
            values = np.array([float(v) for v in fields[1:]])
        except ValueError:
            raise ColmapError(f"{path}:{number}: not a number in {quote(line)}") from None
        if not np.isfinite(values).all() or np.abs(values[:4]).max() < 1e-9:
            raise ColmapError(f"{path}:{number}: pose is not finite or the quaternion is zero")
        names.add(fields[0], f"{path}:{number}")
        poses[fields[0]] = invert_pose(pose_from_qt(values[:4], values[4:]))
    return poses


def format_pose(camera_from_world: np.ndarray) -> str:
    """``QW QX QY QZ TX TY TZ`` of a camera_from_world pose, each as Python's shortest exact repr."""
    qvec = rotmat_to_qvec(camera_from_world[:3, :3])
    return " ".join(repr(float(v)) for v in (*qvec, *camera_from_world[:3, 3]))


def write_query_list(path: str | os.PathLike, queries: list[tuple[str, Camera]]) -> Path:
    """Write ``queries_with_intrinsics.txt`` (atomically)."""
    lines = [f"{name} {camera.to_string()}" for name, camera in queries]
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())
    return Path(path)


def write_queries_gt(path: str | os.PathLike, camera_from_world: dict[str, np.ndarray]) -> Path:
    """Write ``queries_gt.txt`` (atomically) from ``{name: camera_from_world}``."""
    lines = ["# name qw qx qy qz tx ty tz  (world-to-camera, COLMAP convention)"]
    lines += [f"{name} {format_pose(pose)}" for name, pose in camera_from_world.items()]
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())
    return Path(path)
