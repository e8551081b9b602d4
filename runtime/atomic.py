"""Atomic file writes (temp file beside the target, fsync, rename) and file checksums.

A crash or power cut during a write leaves the old file or the new one, never a torn one.
Every file that hierloc and ``hierloc-export`` write whole goes through :func:`write_atomic`
(or its bytes / text / JSON / ``.npy`` / ``.npz`` forms): reports, COLMAP and query-list files,
the synthetic scene's files, bench outputs, the ImageNet weights file, ONNX models, distillation
run files (``config.json``, ``targets.npz``, ``checkpoint.pt``, ``best.pt``) and the DenseVLAD
teacher.

What does not, and why:

* A map is a directory: :meth:`hierloc.map.Map.save` writes its files into a temporary
  directory beside the target and renames the directory (a directory-level atomic save).
  The synthetic scene is written the same way, its files through this module.
* Append-only JSON-lines logs (replay's ``poses.jsonl``, the service's output, distillation's
  ``log.jsonl``) are appended to, never replaced: each line is written, flushed and fsync'ed,
  so a crash loses at most the line being written, and ``replay --resume`` reads the complete
  lines back. Replacing the whole file per line would cost O(lines) per frame.
* ``hierloc serve``'s ``--latest`` file is replaced through here too; its drop-folder frames are
  moved (rename, or copy + fsync + rename across filesystems), not rewritten.
* Map building's task results (``--work``, :mod:`hierloc.build.graph`) are renamed into place
  without an fsync each (measured 28 ms per file here under load, against 2 ms to write it): a
  result a power cut left empty is found incomplete when the build resumes, and redone.
* ``numba_setup`` writes an empty probe file to test that a cache directory is writable.
* Distillation's scratch cache (``cache/trunk.onnx``, re-exported every run, and
  ``cache/trunk_features.npy``, a memory map filled in place under a ``.partial`` name and
  renamed when complete) is rebuilt whenever it is missing or of the wrong shape.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], object], fsync: bool = True) -> None:
    """``write(handle)`` fills a temporary file beside ``path``; it is fsync'ed and renamed onto
    ``path`` only if ``write`` returns (an exception leaves ``path`` as it was). ``fsync=False``:
    still never a torn file for a reader, but a power cut may leave an empty one: for caches that
    check what they read back (map building's task results, :mod:`hierloc.build.graph`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    os.close(fd)
    try:
        with open(temp, "wb") as handle:  # by name: some writers (onnx.save) read handle.name
            write(handle)
            handle.flush()
            if fsync:
                os.fsync(handle.fileno())
        os.chmod(temp, 0o644)  # mkstemp makes the file private; the file it replaces was not
        os.replace(temp, path)
    except BaseException:
        if os.path.exists(temp):
            os.unlink(temp)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    write_atomic(path, lambda handle: handle.write(data))


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def write_npy_atomic(path: str | os.PathLike, array: np.ndarray) -> None:
    write_atomic(path, lambda handle: np.save(handle, np.ascontiguousarray(array), allow_pickle=False))


def write_npz_atomic(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    # np.savez needs a seekable file (a zip): the real one is.
    write_atomic(path, lambda handle: np.savez(handle, **arrays))


def sha256_file(path: str | os.PathLike, block_size: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(block_size), b""):
            digest.update(block)
    return digest.hexdigest()


def retry_io(what: str, step, logger, tries: int = 3, retry_s: float = 0.05) -> bool:
    """Run an I/O step, retrying transient errors (with a growing pause); False, logged, when
    it keeps failing or the file vanished (``FileNotFoundError`` is not transient)."""
    for attempt in range(tries):
        try:
            step()
            return True
        except FileNotFoundError as error:
            logger.warning(f"{what}: {error.strerror or error} (vanished)")
            return False
        except OSError as error:
            if attempt + 1 == tries:
                logger.warning(f"{what}: {error.strerror or error}; giving up after {tries} tries")
                return False
            time.sleep(retry_s * (attempt + 1))
    return False
