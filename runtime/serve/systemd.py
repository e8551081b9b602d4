"""The service's side of systemd and of the host: sd_notify without libsystemd (READY, WATCHDOG,
STATUS, RELOADING, EXTEND_TIMEOUT_USEC), the start-up allowance while TensorRT builds engines,
and the flock instance locks. Nothing here knows about localization."""

from __future__ import annotations

import fcntl
import os
import socket
import threading
import time
from pathlib import Path


class ServiceError(ValueError):
    """The service cannot start (another instance holds the incoming folder or the output)."""


def take_lock(path: Path):
    """An exclusive lock on ``path`` held while the returned handle is open (flock: released by
    the kernel when the process dies, so a crash leaves no stale lock)."""
    handle = open(path, "a+")
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        raise ServiceError(f"{path}: another hierloc serve is running on this folder or output") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


class Notifier:
    """sd_notify without libsystemd: one datagram per message to $NOTIFY_SOCKET, if set."""

    def __init__(self, address: str | None = None):
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        if address and address.startswith("@"):
            address = "\0" + address[1:]  # abstract namespace
        self.address = address or None
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) if self.address else None
        self._lock = threading.Lock()

    def __call__(self, message: str) -> None:
        if self._socket is None:
            return
        with self._lock:
            try:
                self._socket.sendto(message.encode(), self.address)
            except OSError:
                pass  # systemd gone or not listening: nothing to tell

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()


class StartupExtender:
    """While a long first start runs (a TensorRT engine build: minutes), ask systemd for more
    time in ``step_s`` steps, up to ``max_s`` in all, so TimeoutStartSec= still ends a hung one."""

    def __init__(self, notify, enabled: bool, step_s: float = 30.0, max_s: float = 1200.0):
        self.notify, self.enabled, self.step_s, self.max_s = notify, enabled, step_s, max_s
        self._done = threading.Event()
        self._thread = None

    def __enter__(self):
        if self.enabled:
            self._thread = threading.Thread(target=self._run, name="hierloc-extend", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        started = time.monotonic()
        while not self._done.is_set() and time.monotonic() - started < self.max_s:
            self.notify(f"EXTEND_TIMEOUT_USEC={int(2 * self.step_s * 1e6)}")
            self._done.wait(self.step_s)

    def __exit__(self, *exc):
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
