"""TUM RGB-D trajectories: one line per pose, ``timestamp tx ty tz qx qy qz qw``.

The pose is ``world_from_camera`` (the camera's position and orientation in the world), the
quaternion Hamilton with the scalar last, as the TUM benchmark and ``evo`` read it. Lines that
start with ``#`` are comments. Only localized frames have a line.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import write_text_atomic
from ..geometry import pose_matrix, qvec_to_rotmat, rotmat_to_qvec
from .inputs import UniqueKeys, numbered_lines, quote

HEADER = "# timestamp tx ty tz qx qy qz qw  (world_from_camera)"


def format_tum_line(timestamp: float, world_from_camera: np.ndarray) -> str:
    w, x, y, z = rotmat_to_qvec(np.asarray(world_from_camera)[:3, :3])
    t = np.asarray(world_from_camera)[:3, 3]
    return " ".join(repr(float(v)) for v in (timestamp, *t, x, y, z, w))


def write_tum(path: str | os.PathLike, poses, comment: str = "") -> Path:
    """Write ``[(timestamp, world_from_camera 4x4)]`` atomically; ``comment``: extra ``#`` lines."""
    lines = [HEADER] + [f"# {line}" for line in comment.splitlines() if line]
    lines += [format_tum_line(float(ts), T) for ts, T in poses]
    write_text_atomic(path, "\n".join(lines) + "\n")
    return Path(path)


def read_tum(path: str | os.PathLike) -> list[tuple[float, np.ndarray]]:
    """``[(timestamp, world_from_camera)]``; an error names the file and line."""
    return [(ts, T) for _, ts, T in read_tum_lines(path)]


def read_tum_lines(path: str | os.PathLike) -> list[tuple[int, float, np.ndarray]]:
    """``[(line number, timestamp, world_from_camera)]``; an error names the file and line."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: TUM trajectory not found")
    poses = []
    stamps = UniqueKeys("timestamp")
    for number, line in numbered_lines(path, "TUM trajectory"):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8:
            raise ValueError(f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw', got {len(fields)} fields")
        try:
            ts, tx, ty, tz, qx, qy, qz, qw = (float(v) for v in fields)
        except ValueError:
            raise ValueError(f"{path}:{number}: not a number in {quote(line)}") from None
        q = np.array([qw, qx, qy, qz])
        if not np.isfinite(q).all() or np.abs(q).max() < 1e-9 or not np.isfinite([ts, tx, ty, tz]).all():
            raise ValueError(f"{path}:{number}: pose is not finite or the quaternion is zero")
        stamps.add(ts, f"{path}:{number}")
        poses.append((number, ts, pose_matrix(qvec_to_rotmat(q), np.array([tx, ty, tz]))))
    return poses
