"""An image folder with a trajectory from a SLAM system (issue 20): the poses of map building.

* TUM (``--trajectory-format tum``): ``stamp tx ty tz qx qy qz qw`` per line, ``world_from_camera``
  (:mod:`hierloc.formats.tum`). An image's stamp is in its file name (``1305031229.528748.png``) or
  in a TUM ``rgb.txt``-style list (``stamp file`` per line, ``--image-list``); its pose is the
  trajectory's at that stamp, interpolated (linear + slerp) between two poses no more than
  ``max_pose_gap`` seconds apart, as for a bag (an image outside is skipped and counted).
* KITTI (``--trajectory-format kitti``): one 3x4 ``world_from_camera`` row (12 numbers) per image,
  images in name order; KITTI files carry no time, so a frame's stamp is its index.

Duplicate stamps and stamps going backwards are refused with the line number.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import rotmat_to_qvec
from ..images import IMAGE_SUFFIXES
from .posetrack import DEFAULT_MAX_POSE_GAP_S, MAX_POSE_GAP_S, PoseTrack
from .tum import read_tum_lines

FORMATS = ("tum", "kitti")


@dataclass
class TrajectoryFrame:
    index: int  # position in the image list
    name: str  # relative to the image folder
    stamp: float
    path: Path
    world_from_camera: np.ndarray | None
    problem: str = ""


def read_tum_trajectory(path: str | os.PathLike) -> list[tuple[float, np.ndarray]]:
    """TUM poses, refusing duplicate stamps and stamps going backwards (with the line number)."""
    lines = read_tum_lines(path)
    for (_, previous, _), (number, stamp, _) in zip(lines, lines[1:]):
        if stamp == previous:
            raise ValueError(f"{path}:{number}: stamp {stamp!r} repeats the previous line's")
        if stamp < previous:
            raise ValueError(f"{path}:{number}: stamp {stamp!r} is before the previous line's {previous!r} (stamps going backwards)")
    if not lines:
        raise ValueError(f"{path}: no pose in the TUM trajectory")
    return [(stamp, T) for _, stamp, T in lines]


#: how far a KITTI row's 3x3 part may be from a rotation (``R^T R - I``, largest entry): the
#: files carry 9-digit decimals, so a real rotation is within 1e-6; a scaled or sheared one is not
ROTATION_TOLERANCE = 1e-4


def read_kitti_trajectory(path: str | os.PathLike) -> list[np.ndarray]:
    """KITTI poses: one 3x4 row-major ``world_from_camera`` per line; a 3x3 part that is not a
    rotation (not orthonormal, or a reflection) is refused with its line, before any work."""
    from .inputs import text_lines

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: KITTI trajectory not found")
    poses = []
    for number, line in text_lines(path, "KITTI trajectory"):
        try:
            values = np.array([float(v) for v in line.split()])
        except ValueError:
            raise ValueError(f"{path}:{number}: not a number in {line[:80]!r}") from None
        if values.size != 12 or not np.isfinite(values).all():
            raise ValueError(f"{path}:{number}: expected 12 finite numbers (a 3x4 world_from_camera), got {values.size}")
        T = np.eye(4)
        T[:3] = values.reshape(3, 4)
        R = T[:3, :3]
        with np.errstate(over="ignore", invalid="ignore"):  # 1e308 entries: refused below, not warned about
            off = float(np.abs(R.T @ R - np.eye(3)).max())
            determinant = float(np.linalg.det(R))
        if not off <= ROTATION_TOLERANCE or not determinant > 0:
            raise ValueError(
                f"{path}:{number}: the 3x3 part is not a rotation (|R^T R - I| = {off:.2g} > {ROTATION_TOLERANCE:g}, det {determinant:.4f})"
            )
        poses.append(T)
    if not poses:
        raise ValueError(f"{path}: no pose in the KITTI trajectory")
    return poses


def stamp_from_name(name: str) -> float | None:
    """``1305031229.528748.png`` -> 1305031229.528748 (None when the name is not a stamp)."""
    stem = Path(name).name
    for suffix in sorted(IMAGE_SUFFIXES, key=len, reverse=True):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    try:
        value = float(stem)
    except ValueError:
        return None
    return value if np.isfinite(value) else None


def read_image_list(path: str | os.PathLike, images_dir: Path | None = None) -> list[tuple[float, str]]:
    """A TUM ``rgb.txt``: ``stamp file`` per line (``#`` comments); each file a relative path inside
    ``images_dir`` (no ``..``, not absolute: refused with its line, as every image-name surface)."""
    from .inputs import inside_folder, text_lines

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: image list not found")
    items = []
    for number, line in text_lines(path, "image list"):
        fields = line.split()
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: expected 'stamp file', got {line[:80]!r}")
        try:
            stamp = float(fields[0])
        except ValueError:
            raise ValueError(f"{path}:{number}: stamp {fields[0]!r} is not a number") from None
        if not np.isfinite(stamp):
            raise ValueError(f"{path}:{number}: stamp {fields[0]!r} is not finite")
        if items and stamp <= items[-1][0]:
            raise ValueError(f"{path}:{number}: stamp {stamp!r} is not after the previous line's {items[-1][0]!r}")
        if images_dir is not None:
            try:
                inside_folder(images_dir, fields[1], f"--images {images_dir}")
            except ValueError as error:
                raise ValueError(f"{path}:{number}: {error}") from None
        items.append((stamp, fields[1]))
    return items


def list_folder_images(images_dir: Path) -> list[str]:
    return sorted(p.name for p in images_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def trajectory_frames(
    images_dir: str | os.PathLike,
    trajectory: str | os.PathLike,
    fmt: str,
    image_list: str | os.PathLike | None = None,
    max_pose_gap: float = DEFAULT_MAX_POSE_GAP_S,
) -> list[TrajectoryFrame]:
    """Every image of the folder (or the list) with its pose, in stream order."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise ValueError(f"{images_dir}: image folder not found")
    if fmt not in FORMATS:
        raise ValueError(f"--trajectory-format {fmt!r}: use one of {', '.join(FORMATS)}")
    if not 0 < max_pose_gap <= MAX_POSE_GAP_S:
        raise ValueError(f"--max-pose-gap must be > 0 and <= {MAX_POSE_GAP_S:g} seconds, got {max_pose_gap}")
    if fmt == "kitti":
        if image_list is not None:
            raise ValueError("--image-list is for TUM trajectories (KITTI pairs poses with images in name order)")
        names = list_folder_images(images_dir)
        poses = read_kitti_trajectory(trajectory)
        if len(poses) != len(names):
            raise ValueError(
                f"{trajectory}: {len(poses)} KITTI poses for {len(names)} images in {images_dir} (one pose per image, in name order)"
            )
        return [TrajectoryFrame(i, name, float(i), images_dir / name, T) for i, (name, T) in enumerate(zip(names, poses))]
    if image_list is not None:
        items = read_image_list(image_list, images_dir)
    else:
        items = []
        for name in list_folder_images(images_dir):
            stamp = stamp_from_name(name)
            if stamp is None:
                raise ValueError(
                    f"{images_dir / name}: no stamp in the file name (TUM names images SECONDS.FRACTION.png): give --image-list"
                )
            items.append((stamp, name))
        items.sort()
        for (previous, first), (stamp, name) in zip(items, items[1:]):
            if stamp == previous:
                raise ValueError(f"{images_dir}: {first} and {name} have the same stamp {stamp!r}")
    if not items:
        raise ValueError(f"{images_dir}: no images")
    track = PoseTrack()
    for stamp, T in read_tum_trajectory(trajectory):
        w, x, y, z = rotmat_to_qvec(T[:3, :3])
        track.add(int(round(stamp * 1e9)), T[:3, 3], (x, y, z, w))
    frames = []
    for index, (stamp, name) in enumerate(items):
        T, why = track.at(int(round(stamp * 1e9)), max_pose_gap)
        frames.append(TrajectoryFrame(index, name, stamp, images_dir / name, T, "" if T is not None else f"no pose: {why}"))
    return frames
