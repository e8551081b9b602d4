"""``hierloc serve``: the long-running localization service for the robot (run by systemd).

The camera side drops frames into an incoming folder (written under a temporary name or as a
dotfile, then renamed, so a half-written frame is never read). The service localizes each
frame in arrival order and

* appends one JSON line per frame to ``--out`` (flushed and fsync'ed: a power cut loses at
  most the frame in flight),
* replaces ``--latest`` atomically (temp file + rename) with the newest result, for consumers
  that only want the current pose,
* moves the frame to ``--done`` (or deletes it with ``--delete``); an unreadable frame goes to
  ``rejected/`` with the reason logged, and the service keeps running.

Under systemd (``Type=notify``) it reports READY once the map is loaded and the kernels are
compiled, pings the watchdog every loop, and stops cleanly on SIGTERM after the frame in flight.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from .atomic import write_text_atomic
from .features import IMAGE_SUFFIXES, read_image
from .log import get_logger

logger = get_logger("service")


def _notify(message: str) -> None:
    """sd_notify without libsystemd: one datagram to $NOTIFY_SOCKET, if systemd gave one."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.sendto(message.encode(), address)
    except OSError:
        pass


def pending_frames(folder: Path) -> list[Path]:
    frames = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]
    return sorted(frames, key=lambda p: (p.stat().st_mtime_ns, p.name))


class Service:
    def __init__(
        self, localizer, camera, watch: Path, out: Path, latest: Path | None = None, done: Path | None = None, delete: bool = False
    ):
        self.localizer = localizer
        self.camera = camera
        self.watch = Path(watch)
        self.out = Path(out)
        self.latest = Path(latest) if latest else None
        self.done = Path(done) if done else self.watch / "done"
        self.delete = delete
        self.rejected = self.watch / "rejected"
        self.stopping = False
        self.frames = 0
        self.localized = 0
        self.failed_frames = 0
        for folder in (self.watch, self.rejected, self.done, self.out.parent):
            folder.mkdir(parents=True, exist_ok=True)
        self._out = open(self.out, "a")

    def stop(self, *_):
        self.stopping = True

    def _retire(self, frame: Path, rejected: bool) -> None:
        if rejected:
            os.replace(frame, self.rejected / frame.name)
        elif self.delete:
            frame.unlink(missing_ok=True)
        else:
            os.replace(frame, self.done / frame.name)

    def process(self, frame: Path) -> dict:
        record = {"name": frame.name, "time": time.time()}
        try:
            image = read_image(frame)
            result = self.localizer.localize(image, self.camera)
            record.update(result.to_dict())
        except Exception as error:  # a bad frame must never stop the robot's localization
            record.update({"success": False, "reason": f"error: {type(error).__name__}: {error}"})
            self.failed_frames += 1
            logger.warning(f"{frame}: {record['reason']}")
            self._retire(frame, rejected=True)
        else:
            self._retire(frame, rejected=False)
        self.frames += 1
        self.localized += bool(record.get("success"))
        line = json.dumps(record)
        self._out.write(line + "\n")
        self._out.flush()
        os.fsync(self._out.fileno())
        if self.latest is not None:
            write_text_atomic(self.latest, line + "\n")
        return record

    def run(self, poll_s: float = 0.02, max_frames: int = 0, idle_exit_s: float = 0.0) -> int:
        _notify("READY=1")
        logger.info(f"watching {self.watch}, writing {self.out}")
        idle_since = time.monotonic()
        while not self.stopping:
            _notify("WATCHDOG=1")
            frames = pending_frames(self.watch)
            if not frames:
                if idle_exit_s and time.monotonic() - idle_since > idle_exit_s:
                    break
                time.sleep(poll_s)
                continue
            idle_since = time.monotonic()
            for frame in frames:
                if self.stopping:
                    break
                self.process(frame)
                if self.frames % 100 == 0:
                    _notify(f"STATUS={self.frames} frames, {self.localized} localized")
                if max_frames and self.frames >= max_frames:
                    self.stopping = True
        _notify("STOPPING=1")
        self._out.close()
        logger.info(f"stopped after {self.frames} frames ({self.localized} localized, {self.failed_frames} bad)")
        return 0
