"""``hierloc serve``: the long-running localization service for the robot (run by systemd).

The camera side drops frames into an incoming folder (written under a temporary name or as a
dotfile, then renamed, so a half-written frame is never read). The service localizes each
frame in arrival order and

* appends one JSON line per frame to ``--out`` (flushed and fsync'ed) **before** the frame is
  retired, so a power cut or a full disk never loses a frame: at worst the frame is localized
  again (a torn last line is cut off when the service starts; a frame whose record is already
  the last line is retired without a second one);
* replaces ``--latest`` atomically (temp file + rename) with the newest result, for consumers
  that only want the current pose;
* moves the frame to ``--done`` (or deletes it with ``--delete``), copying when ``--done`` is
  on another filesystem; an unreadable frame goes to ``rejected/`` with the reason logged.
  I/O errors are retried, then logged: the service keeps running (a frame that cannot be
  moved stays where it is and is not localized again; results that cannot be written keep
  their frames in the folder until the disk takes them);
* images are read from bytes (OpenCV never sees a path) and refused above
  ``features.max_image_pixels`` from their header, before decoding.

One instance per incoming folder and output: a second one refuses to start (file locks). A
map and profile that cannot localize at all (e.g. retrieval descriptors that do not fit the
model) are refused before READY: ``Localizer(...)`` raises, and READY is sent only by
:meth:`Service.run`.

Under systemd (``Type=notify``) it reports READY once the map is loaded and the kernels are
compiled, pings the watchdog every loop, and stops cleanly on SIGTERM after the frame in flight.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import time
from pathlib import Path

from .atomic import write_text_atomic
from .features import DEFAULT_MAX_IMAGE_PIXELS, IMAGE_SUFFIXES, read_image
from .log import get_logger

logger = get_logger("service")

LOCK_NAME = ".hierloc-serve.lock"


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
    """Frames waiting in ``folder``, oldest first; a frame that vanishes while listed is skipped."""
    frames = []
    try:
        entries = list(os.scandir(folder))
    except OSError as error:
        logger.warning(f"{folder}: cannot list ({error.strerror or error})")
        return []
    for entry in entries:
        name = entry.name
        if name.startswith(".") or Path(name).suffix.lower() not in IMAGE_SUFFIXES:
            continue
        try:
            if not entry.is_file():
                continue
            mtime = entry.stat().st_mtime_ns
        except OSError:  # vanished between listing and stat
            continue
        frames.append((mtime, name, Path(entry.path)))
    return [path for _, _, path in sorted(frames)]


class ServiceError(ValueError):
    """The service cannot start (another instance holds the incoming folder or the output)."""


def repair_torn_tail(path: Path) -> dict | None:
    """Cut a torn last line (a power cut mid-append) off a JSON-lines file; return the last
    complete record (None if there is none).

    Results are written before frames are retired, so the frame of a torn record is still in
    the incoming folder and is localized again: nothing is lost."""
    if not path.exists():
        return None
    with open(path, "r+b") as handle:
        size = handle.seek(0, os.SEEK_END)
        end, tail = size, b""
        while end > 0 and b"\n" not in tail:  # back to the last newline, 64 KiB at a time
            start = max(0, end - (1 << 16))
            handle.seek(start)
            tail = handle.read(end - start) + tail
            end = start
        complete = end + tail.rfind(b"\n") + 1  # 0 when no line is complete
        if complete != size:
            handle.truncate(complete)
            handle.flush()
            os.fsync(handle.fileno())
            logger.warning(f"{path}: cut a torn last line ({size - complete} bytes) left by an interrupted write")
        tail = tail[: complete - end] if complete > end else b""
    last = tail.rstrip(b"\n").rsplit(b"\n", 1)[-1]
    try:
        record = json.loads(last)
    except (ValueError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) else None


class Service:
    #: tries of an I/O step before the service degrades (leaves the frame, logs, backs off)
    io_tries = 3
    io_retry_s = 0.05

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
        self.io_errors = 0
        self.persist_failed = False
        self._stuck: set[str] = set()  # frames persisted but not retired (I/O error): not redone
        profile = getattr(localizer, "profile", None)
        self.max_pixels = profile.features.max_image_pixels if profile is not None else DEFAULT_MAX_IMAGE_PIXELS
        for folder in (self.watch, self.rejected, self.done, self.out.parent):
            folder.mkdir(parents=True, exist_ok=True)
        self._locks = [self._lock(self.watch / LOCK_NAME), self._lock(self.out.with_name(f".{self.out.name}.lock"))]
        self._last_record = repair_torn_tail(self.out)
        self._out = open(self.out, "ab")

    def _lock(self, path: Path):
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

    def close(self) -> None:
        if not self._out.closed:
            self._out.close()
        for handle in self._locks:
            handle.close()
        self._locks = []

    def stop(self, *_):
        self.stopping = True

    def _try(self, what: str, step) -> bool:
        """Run an I/O step, retrying transient errors; False (logged) if it keeps failing."""
        for attempt in range(self.io_tries):
            try:
                step()
                return True
            except FileNotFoundError as error:
                logger.warning(f"{what}: {error.strerror or error} (vanished)")
                return False
            except OSError as error:
                if attempt + 1 == self.io_tries:
                    self.io_errors += 1
                    logger.warning(f"{what}: {error.strerror or error}; giving up after {self.io_tries} tries")
                    return False
                time.sleep(self.io_retry_s * (attempt + 1))
        return False

    def _move(self, frame: Path, folder: Path) -> None:
        target = folder / frame.name
        try:
            os.replace(frame, target)
        except OSError as error:
            if error.errno != errno.EXDEV:
                raise
            # --done on another filesystem: copy under a dotfile name, fsync, rename, then unlink.
            temp = folder / f".{frame.name}.part"
            try:
                shutil.copyfile(frame, temp)
                with open(temp, "rb") as handle:
                    os.fsync(handle.fileno())
                os.replace(temp, target)
            except BaseException:
                temp.unlink(missing_ok=True)  # a full --done disk leaves no partial copy behind
                raise
            frame.unlink()

    def _retire(self, frame: Path, rejected: bool) -> None:
        if rejected:
            ok = self._try(f"{frame}: moving to {self.rejected}", lambda: self._move(frame, self.rejected))
        elif self.delete:
            ok = self._try(f"{frame}: deleting", lambda: frame.unlink(missing_ok=True))
        else:
            ok = self._try(f"{frame}: moving to {self.done}", lambda: self._move(frame, self.done))
        if not ok and os.path.lexists(frame):
            self._stuck.add(frame.name)  # its result is written: do not localize it again

    def _persist(self, line: bytes) -> bool:
        """Append one record durably; a failed append is cut back so no line is torn."""
        start = self._out.tell()

        def append():
            try:
                self._out.write(line)
                self._out.flush()
                os.fsync(self._out.fileno())
            except OSError:
                try:
                    self._out.seek(0, os.SEEK_END)
                    self._out.truncate(start)
                except OSError:
                    pass
                raise

        return self._try(f"{self.out}: writing a result", append)

    def process(self, frame: Path) -> dict | None:
        """Localize one frame, write its record, then retire the frame. None: the record could
        not be written, so the frame stays where it is and is tried again later."""
        last, self._last_record = self._last_record, None
        if last is not None and last.get("name") == frame.name:
            # Its record is the last line already (stopped between writing and retiring).
            self._retire(frame, rejected=str(last.get("reason", "")).startswith("error:"))
            return None
        record = {"name": frame.name, "time": time.time()}
        rejected = False
        try:
            image = read_image(frame, self.max_pixels)
            result = self.localizer.localize(image, self.camera)
            record.update(result.to_dict())
        except Exception as error:  # a bad frame must never stop the robot's localization
            record.update({"success": False, "reason": f"error: {type(error).__name__}: {error}"[:2000]})
            rejected = True
            logger.warning(f"{frame}: {record['reason']}")
        line = json.dumps(record)
        if not self._persist((line + "\n").encode("ascii")):
            self.persist_failed = True
            return None
        self.persist_failed = False
        self.frames += 1
        self.localized += bool(record.get("success"))
        self.failed_frames += rejected
        if self.latest is not None:
            self._try(f"{self.latest}: replacing", lambda: write_text_atomic(self.latest, line + "\n"))
        self._retire(frame, rejected=rejected)
        return record

    def run(self, poll_s: float = 0.02, max_frames: int = 0, idle_exit_s: float = 0.0) -> int:
        _notify("READY=1")
        logger.info(f"watching {self.watch}, writing {self.out}")
        idle_since = time.monotonic()
        backoff = 0.0
        try:
            while not self.stopping:
                _notify("WATCHDOG=1")
                frames = [f for f in pending_frames(self.watch) if f.name not in self._stuck]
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
                    if self.persist_failed:
                        # Results cannot be written (disk full?): keep the frames, wait, try again.
                        backoff = min(max(backoff * 2, 0.1), 5.0)
                        time.sleep(backoff)
                        break
                    backoff = 0.0
                    if self.frames and self.frames % 100 == 0:
                        _notify(f"STATUS={self.frames} frames, {self.localized} localized")
                    if max_frames and self.frames >= max_frames:
                        self.stopping = True
        finally:
            _notify("STOPPING=1")
            self.close()
        logger.info(
            f"stopped after {self.frames} frames ({self.localized} localized, {self.failed_frames} bad, {self.io_errors} I/O errors)"
        )
        return 0
