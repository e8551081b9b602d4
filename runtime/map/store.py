"""A map directory on disk: atomic saves, checked loads, and the recovery of interrupted saves.

Saving is atomic: everything is written and fsync'ed into a sibling temp directory, which then
replaces the map (the old one is moved aside first and removed last; a crash between those two
renames is recovered by the next load and the next save, which also removes leftovers). Only a
hierloc map is ever replaced. Loading checks every file's sha256 and the manifest's own
(``manifest_sha256``), so a corrupted map never localizes. This module knows files, not the map:
:mod:`.model` turns what it reads into a :class:`~hierloc.map.Map`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np

from ..atomic import sha256_file
from ..log import get_logger
from .schema import (
    FORMAT,
    MANIFEST,
    MANIFEST_CHECKSUM,
    READABLE_VERSIONS,
    MapError,
    check_manifest_shape,
    fail,
    is_map_dir,
    manifest_checksum,
    read_manifest,
    short,
    upgrade_v1,
)

logger = get_logger("map")


def write_map_dir(path: str | os.PathLike, manifest: dict, arrays: dict) -> Path:
    """Write ``manifest`` (without its ``arrays`` table, added here) and ``arrays`` as a map
    directory at ``path``, atomically, replacing the hierloc map there.

    Anything at ``path`` other than a hierloc map (or an empty directory) is refused, never
    deleted. Steps: write and fsync every file into ``.NAME.tmp-<stamp>``; move the old map
    to ``.NAME.old-<stamp>``; move the new one in; fsync the parent; remove the old one.
    ``<stamp>`` is a zero-padded nanosecond time and the pid, bumped past any stamp already
    there, so the newest leftover is the one that sorts last (see :func:`recover_interrupted_save`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover_interrupted_save(path)
    refuse_to_replace(path)
    remove_leftovers(path)
    stamp = next_stamp(path)
    temp = path.parent / f".{path.name}.tmp-{stamp}"
    temp.mkdir()
    try:
        manifest = dict(manifest)
        manifest["arrays"] = {}
        for name, array in arrays.items():
            file = temp / f"{name}.npy"
            with open(file, "wb") as handle:
                np.save(handle, np.ascontiguousarray(array), allow_pickle=False)
                handle.flush()
                os.fsync(handle.fileno())
            manifest["arrays"][name] = {
                "file": file.name,
                "dtype": str(array.dtype),
                "shape": list(array.shape),
                "bytes": file.stat().st_size,
                "sha256": sha256_file(file),
            }
        manifest[MANIFEST_CHECKSUM] = manifest_checksum(manifest)
        with open(temp / MANIFEST, "w") as handle:
            json.dump(manifest, handle, indent=1)
            handle.flush()
            os.fsync(handle.fileno())
        fsync_dir(temp)
        aside = None
        if path.exists():
            aside = path.parent / f".{path.name}.old-{stamp}"
            os.rename(path, aside)
        os.rename(temp, path)
        fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)  # a crash here leaves a leftover the next save removes
    return path


def read_map_dir(path: str | os.PathLike, verify: bool = True, mmap: bool = True, strict: bool = False) -> tuple[dict, dict, str]:
    """``(manifest, arrays, integrity)`` of a map directory: the manifest as version 2 (an older one
    upgraded), the arrays memory-mapped (``mmap``), what was checked.

    The checksums are checked by default because a map with flipped bytes or shifted
    points loads and localizes with confident wrong poses. Cost measured at the paper's map
    size (1,400 keyframes, 455k points, 1.8M observations, 149 MB with FREAK and retrieval
    arrays): sha256 104 ms, crc32 47 ms, reading alone 16 ms (files in the page cache, one
    x86 core with SHA extensions; ARMv8 has them too). sha256 needs no new format field and
    is not forgeable by accident, so it is what the loader checks.

    A manifest saved before manifests carried ``manifest_sha256`` loads with a warning
    (its array files are still checked); ``strict=True`` (``map verify``) refuses it.
    """
    path = Path(path)
    recover_interrupted_save(path)
    manifest_path = path / MANIFEST
    if not path.is_dir():
        raise fail(path, "no map directory here")
    if not manifest_path.is_file():
        raise fail(manifest_path, "missing: not a hierloc map (no manifest)")
    manifest = read_manifest(manifest_path)
    if manifest.get("format") != FORMAT:
        raise fail(manifest_path, f"not a {FORMAT} manifest")
    version = manifest.get("format_version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise fail(
            manifest_path,
            f"format version {short(version)}, this hierloc reads versions {', '.join(map(str, READABLE_VERSIONS))}",
        )
    check_manifest_shape(manifest, manifest_path)
    integrity = "sha256 checked" if verify else "not checked (verify=False)"
    if verify and MANIFEST_CHECKSUM not in manifest:
        # Saved before manifests carried their own checksum: the array files are still
        # checked; said in the log and in `map info`, refused by `map verify`.
        integrity = f"array files sha256 checked; manifest not checked (no {MANIFEST_CHECKSUM}: re-save the map)"
        if strict:
            raise fail(manifest_path, f"no {MANIFEST_CHECKSUM} (saved by an older hierloc): re-save the map")
        logger.warning(f"{manifest_path}: {integrity}")
    elif verify and manifest[MANIFEST_CHECKSUM] != manifest_checksum(manifest):
        raise fail(manifest_path, "checksum mismatch (the manifest was changed or corrupted)")
    entries = manifest["arrays"]
    arrays = {}
    for name, entry in entries.items():
        file = path / entry["file"]
        if not file.is_file():
            raise fail(file, "missing")
        size = file.stat().st_size
        if size != entry["bytes"]:
            raise fail(file, f"size is {size} bytes, manifest says {entry['bytes']} (truncated or replaced)")
        if verify and sha256_file(file) != entry["sha256"]:
            raise fail(file, "checksum mismatch (corrupted)")
        try:
            arrays[name] = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (ValueError, OSError, EOFError) as error:
            raise fail(file, f"not a readable .npy array ({short(str(error), 200)})") from None
        if list(arrays[name].shape) != list(entry["shape"]):
            raise fail(file, f"shape {arrays[name].shape} differs from the manifest's {short(entry['shape'])}")
        if str(arrays[name].dtype) != entry["dtype"]:
            raise fail(file, f"dtype {arrays[name].dtype} differs from the manifest's {short(entry['dtype'])}")
    if version == 1:
        # checked as written (above); used as version 2 from here on
        manifest = upgrade_v1(manifest)
        integrity += "; format version 1, upgraded in memory (hierloc map upgrade re-saves it)"
    return manifest, arrays, integrity


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def foreign_map_entries(folder: Path) -> list[str]:
    """What a hierloc map directory holds besides its own files (``manifest.json`` and the
    arrays it lists): results, notes, anything a save over it would delete (issue 23)."""
    try:
        manifest = read_manifest(Path(folder) / MANIFEST)
        arrays = manifest.get("arrays", {})
        own = {MANIFEST} | {str(a.get("file")) for a in arrays.values() if isinstance(a, dict)} if isinstance(arrays, dict) else {MANIFEST}
    except (MapError, OSError, AttributeError):
        # an unreadable manifest: only .npy files count as the map's
        return sorted(e.name for e in os.scandir(folder) if e.name != MANIFEST and not e.name.endswith(".npy"))
    return sorted(e.name for e in os.scandir(folder) if e.name not in own)


def check_can_save(path: str | os.PathLike) -> None:
    """Raise :class:`MapError` now if a map save would refuse ``path`` (before a long build)."""
    refuse_to_replace(Path(path))


def refuse_to_replace(path: Path) -> None:
    """Only a hierloc map (or an empty directory) at ``path`` may be replaced."""
    if not os.path.lexists(path):
        return
    if path.is_symlink() or not path.is_dir():
        raise fail(path, "exists and is not a directory (a file or a symlink); refusing to replace it with a map")
    if is_map_dir(path):
        foreign = foreign_map_entries(path)  # a map's directory holding other things: never deleted (issue 23)
        if foreign:
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            raise fail(path, f"holds files that are not the map's ({shown}); refusing to replace it: move them out first")
        return
    if any(path.iterdir()):
        raise fail(path, "exists and is not a hierloc map (no manifest.json); refusing to replace it")


def leftovers(path: Path, kind: str) -> list[Path]:
    """``.NAME.<kind>-<stamp>`` siblings of a map, oldest first (stamps sort by time)."""
    pattern = re.compile(rf"\.{re.escape(path.name)}\.{kind}-(\d{{20}})-(\d+)$")
    found = [p for p in path.parent.iterdir() if pattern.match(p.name)] if path.parent.is_dir() else []
    return sorted(found, key=lambda p: p.name)


def next_stamp(path: Path) -> str:
    """A time stamp (ns, zero-padded) and the pid, later than any leftover's even if the clock
    went back: so 'newest' is never decided by a random name."""
    now = time.time_ns()
    for kind in ("tmp", "old"):
        for leftover in leftovers(path, kind):
            now = max(now, int(leftover.name.rsplit("-", 2)[-2]) + 1)
    return f"{now:020d}-{os.getpid()}"


def remove_leftovers(path: Path) -> None:
    """Temp and old directories of interrupted saves (the map at ``path`` is newer than all)."""
    for kind in ("tmp", "old"):
        for leftover in leftovers(path, kind):
            pid = int(leftover.name.rsplit("-", 1)[-1])
            if kind == "tmp" and pid != os.getpid() and _alive(pid):
                continue  # another process is saving there right now
            shutil.rmtree(leftover, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def recover_interrupted_save(path: Path) -> None:
    """A crash between moving the old map aside and moving the new one in: restore the newest
    old map (a temp directory may be incomplete and is never restored)."""
    if os.path.lexists(path) or not path.parent.is_dir():
        return
    for aside in reversed(leftovers(path, "old")):
        if (aside / MANIFEST).is_file():
            os.rename(aside, path)
            return
