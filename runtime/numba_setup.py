"""A writable numba cache, set up before the first ``@njit(cache=True)`` is imported.

numba silently ignores a read-only ``NUMBA_CACHE_DIR`` and, when it finds no writable cache
location at all (a package installed read-only, a container with a read-only home), functions
decorated with ``cache=True`` fail at import. Every hierloc module that jits imports this
module first, so the cache location is decided once, here:

1. ``NUMBA_CACHE_DIR`` if it is set and writable;
2. otherwise ``$XDG_CACHE_HOME/hierloc/numba`` (default ``~/.cache/hierloc/numba``);
3. otherwise a per-user folder under the system temp dir.

numba reads ``NUMBA_CACHE_DIR`` when ``numba`` is first imported, so this module sets the
variable *before* importing numba, and also patches ``numba.config`` in case numba was
imported earlier by someone else.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return True
    except OSError:
        return False


def choose_cache_dir() -> Path:
    """The first writable location of the list in the module docstring."""
    candidates = []
    if os.environ.get("NUMBA_CACHE_DIR"):
        candidates.append(Path(os.environ["NUMBA_CACHE_DIR"]).expanduser())
    xdg = os.environ.get("XDG_CACHE_HOME")
    candidates.append((Path(xdg) if xdg else Path.home() / ".cache") / "hierloc" / "numba")
    candidates.append(Path(tempfile.gettempdir()) / f"hierloc-numba-{os.getuid() if hasattr(os, 'getuid') else 'user'}")
    for candidate in candidates:
        if _writable(candidate):
            return candidate
    raise OSError(
        "no writable numba cache directory: tried " + ", ".join(str(c) for c in candidates) + " (set NUMBA_CACHE_DIR to a writable folder)"
    )


CACHE_DIR = choose_cache_dir()
os.environ["NUMBA_CACHE_DIR"] = str(CACHE_DIR)

import numba  # noqa: E402  (must come after NUMBA_CACHE_DIR is set)

numba.config.CACHE_DIR = str(CACHE_DIR)

njit = numba.njit
