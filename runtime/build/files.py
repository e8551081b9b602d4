"""The map build's work folder (:mod:`hierloc.build.graph`): content keys for tasks, result files
written atomically and checked complete before reuse, and loads that name a damaged file."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from ..atomic import write_atomic
from ..log import get_logger

logger = get_logger("build")


def task_key(*parts) -> str:
    """The sha256 (24 hex digits) of a task's inputs: JSON values, arrays by their bytes."""
    digest = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            array = np.ascontiguousarray(part)
            digest.update(f"{array.dtype.str}{array.shape}".encode())
            digest.update(array.tobytes())
        else:
            digest.update(json.dumps(part, sort_keys=True, default=str).encode())
        digest.update(b"\0")
    return digest.hexdigest()[:24]


def write_result(path, **arrays: np.ndarray) -> None:
    """A task's ``.npz`` result: atomic, without an fsync per file (:func:`hierloc.atomic.write_atomic`);
    :func:`result_complete` finds one a power cut left empty."""
    write_atomic(path, lambda handle: np.savez(handle, **arrays), fsync=False)


def result_complete(path: Path) -> bool:
    """A finished, undamaged result, verified before it is reused (issue 28): a ``.npz`` whose
    zip directory is readable and whose every array passes its CRC (a power cut's empty file, a
    truncated or overwritten one: redone, never read); a ``.npy`` whose header and length agree."""
    if not path.is_file():
        return False
    try:
        if path.suffix == ".npz":
            with zipfile.ZipFile(path) as archive:
                return archive.testzip() is None and all(n.endswith(".npy") for n in archive.namelist())
        np.load(path, mmap_mode="r", allow_pickle=False)
        return True
    except Exception:  # numpy's header parser raises what its tokenizer raises (TokenError, SyntaxError, ...)
        return False


class WorkFolderError(ValueError):
    """A work-folder result that cannot be read (damaged after it was verified, or by another program)."""


def _damaged(path, error) -> WorkFolderError:
    return WorkFolderError(f"{path}: damaged work-folder result ({type(error).__name__}: {error}); delete it and build again")


def _load(path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    except Exception as error:  # whatever a damaged file makes numpy or zipfile raise: named, one line
        raise _damaged(path, error) from None


def _load_some(path, names) -> dict:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in names if name in data.files}
    except Exception as error:  # whatever a damaged file makes numpy or zipfile raise: named, one line
        raise _damaged(path, error) from None


def _load_array(path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except Exception as error:
        raise _damaged(path, error) from None


TRACK_ARRAYS = ("obs_track", "obs_image", "obs_keypoint", "obs_xy", "order", "starts")


def tracks_complete(folder: Path) -> dict | None:
    """The summary of a finished tracks folder whose files all agree with it (``done.json`` is
    written last); ``None`` when it is missing, damaged or incomplete: the tracks are redone."""
    try:
        summary = json.loads((folder / "done.json").read_text())
        tracks, observations = int(summary["tracks"]), int(summary["observations"])
        int(summary["conflicts"]), float(summary["union_s"])
        lengths = {name: len(np.load(folder / f"{name}.npy", mmap_mode="r", allow_pickle=False)) for name in TRACK_ARRAYS}
    except FileNotFoundError:
        return None
    except Exception as error:  # garbage JSON, a damaged .npy header: redone
        logger.warning("%s: damaged (%s); the tracks are computed again", folder, type(error).__name__)
        return None
    expected = {name: observations for name in TRACK_ARRAYS if name != "starts"} | {"starts": tracks + 1}
    if lengths != expected or not result_complete(folder / "geometry.npz"):
        logger.warning("%s: its files do not agree with done.json; the tracks are computed again", folder)
        return None
    return summary
