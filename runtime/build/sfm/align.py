"""Alignment of an SfM model to known positions: the position readers (COLMAP, TUM, text) and a
robust similarity (Umeyama inside RANSAC)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .images import _is_number
from .options import SfmError


# --- stage 6: alignment --------------------------------------------------------------------------
def read_positions(path, names: list[str]) -> dict[str, np.ndarray]:
    """Known camera centres by image name, from ``--align``: a COLMAP model folder, a TUM
    trajectory (``.tum``, or 8 numeric columns; matched to images whose name is a timestamp), or
    a text/CSV file of ``name x y z`` (commas or spaces; ``#`` comments; a header line is skipped)."""
    path = Path(path)
    if path.is_dir():
        from ...formats.colmap import read_model

        model = read_model(path)
        return {image.name: image.world_from_camera[:3, 3] for image in model.images.values()}
    if not path.is_file():
        raise SfmError(f"--align {path}: no such file or COLMAP model folder")
    from ...formats.inputs import text_lines

    lines = list(text_lines(path, "--align position file", SfmError))
    if not lines:
        raise SfmError(f"--align {path}: no positions in the file")
    first = lines[0][1].replace(",", " ").split()
    if path.suffix.lower() == ".tum" or (len(first) == 8 and all(_is_number(v) for v in first)):
        return _tum_positions(path, names)
    positions = {}
    for index, (number, line) in enumerate(lines):
        fields = line.replace(",", " ").split()
        if len(fields) != 4 or not all(_is_number(v) for v in fields[1:]):
            if index == 0:
                continue  # a header ("name,x,y,z")
            raise SfmError(f"--align {path}:{number}: expected 'name x y z', got {line[:80]!r}")
        xyz = np.array([float(v) for v in fields[1:]])
        if not np.isfinite(xyz).all():
            raise SfmError(f"--align {path}:{number}: position is not finite")
        positions[fields[0]] = xyz
    return positions


def _tum_positions(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    """A TUM trajectory's centres matched to images named by their timestamp (TUM's own
    ``1305031102.175304.png``), each to the nearest pose within half the trajectory's median step."""
    from ...formats.tum import read_tum

    try:
        poses = read_tum(path)
    except ValueError as error:
        raise SfmError(f"--align {error}") from None
    stamps = np.array([t for t, _ in poses])
    order = np.argsort(stamps)
    stamps = stamps[order]
    centres = np.array([poses[i][1][:3, 3] for i in order])
    tolerance = 0.5 * float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1e-3
    positions = {}
    for name in names:
        stem = Path(name).stem
        if not _is_number(stem):
            continue
        t = float(stem)
        i = int(np.clip(np.searchsorted(stamps, t), 1, max(len(stamps) - 1, 1)))
        best = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - t))
        if abs(stamps[best] - t) <= tolerance:
            positions[name] = centres[best]
    if not positions:
        raise SfmError(f"--align {path}: no image name is a timestamp of the trajectory (TUM: images named by their timestamp)")
    return positions


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity ``target ~ s R source + t`` (Umeyama 1991): (s, R, t)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mu_s, target - mu_t
    covariance = b.T @ a / len(source)
    U, D, Vt = np.linalg.svd(covariance)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    variance = (a * a).sum() / len(source)
    scale = float(np.trace(np.diag(D) @ S) / variance) if variance > 0 else 1.0
    return scale, R, mu_t - scale * R @ mu_s


def align_similarity(source: np.ndarray, target: np.ndarray, max_error: float | None = None, seed: int = 0, trials: int = 2000) -> dict:
    """A similarity from ``source`` (SfM centres) to ``target`` (known ones) robust to outliers:
    RANSAC on 3-point samples (Umeyama), inliers within ``max_error`` (target units; default 5 %
    of the target's median distance to its median), then Umeyama on the inliers, iterated while
    the inlier set grows. Returns scale, rotation, translation, the 4x4 ``target_from_sfm`` (s R | t),
    per-point residuals and the inlier mask."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    num = len(source)
    if num < 3:
        raise SfmError(f"--align: {num} image(s) with a known position; a similarity needs at least 3")
    spread = float(np.median(np.linalg.norm(target - np.median(target, axis=0), axis=1)))
    threshold = float(max_error) if max_error is not None else 0.05 * spread
    if not threshold > 0:
        raise SfmError("--align: the known positions are all the same point (no scale to align to)")

    def residuals(s, R, t):
        return np.linalg.norm(source @ R.T * s + t - target, axis=1)

    rng = np.random.default_rng(seed)
    best = np.ones(num, bool)
    best_count = -1
    needed = trials if num > 3 else 1
    trial = 0
    while trial < min(needed, trials):
        trial += 1
        sample = rng.choice(num, 3, replace=False)
        if np.linalg.matrix_rank(source[sample] - source[sample].mean(axis=0), tol=1e-9) < 2:
            continue  # collinear: no rotation
        inliers = residuals(*umeyama(source[sample], target[sample])) <= threshold
        if inliers.sum() > best_count:
            best, best_count = inliers, int(inliers.sum())
            # RANSAC's adaptive stop: enough samples to draw an all-inlier one with 99.9 % confidence
            # (a sample that fits none of the points, not even its own three, says nothing: keep drawing)
            all_inliers = (best_count / num) ** 3
            if all_inliers >= 1:
                needed = 1
            elif all_inliers > 0:
                needed = int(np.ceil(np.log(1e-3) / np.log1p(-all_inliers)))
    if best.sum() < 3:
        best = np.ones(num, bool)  # nothing agrees within the threshold: all, and the residuals say so
    for _ in range(10):
        s, R, t = umeyama(source[best], target[best])
        refreshed = residuals(s, R, t) <= threshold
        if refreshed.sum() < 3 or (refreshed == best).all():
            break
        best = refreshed
    s, R, t = umeyama(source[best], target[best])
    error = residuals(s, R, t)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * R, t
    return {"scale": s, "rotation": R, "translation": t, "target_from_sfm": T, "residuals": error, "inliers": best, "threshold": threshold}
