"""Where the service's frames come from (``hierloc serve --source``), and the camera's intrinsics.

Sources, by the ``--source`` text:

* ``/dev/video0`` or ``v4l2:0``: a V4L2 camera; ``gst:PIPELINE``: a GStreamer pipeline ending in
  ``appsink`` (Jetson CSI cameras: ``nvarguscamerasrc ! ... ! appsink``); both through
  ``cv2.VideoCapture``. A camera that stops delivering is reopened with backoff.
* a video file (``run.mp4``), an image sequence (``frames/%06d.png``) or a folder of images (name
  order): played at ``--rate`` Hz as a camera would deliver them; finite unless ``--loop``.
* ``bag:PATH?topic=/camera/image_raw``: a ROS bag played at its recorded rate or ``--rate``
  (:class:`hierloc.serve.bagsource.BagSource`; the ``[ros]`` extra).
* ``watch:DIR`` (or ``--watch DIR``): the drop folder. Every frame, in arrival order; the camera
  side writes a dotfile or a temporary name and renames it, so a half-written frame is never read.

The streams keep **the newest frame first**: a capture thread puts each frame into a one-slot
buffer (:class:`LatestFrame`) and a frame still there when the next arrives is dropped and
counted. Memory does not grow with a backlog and latency does not grow with load.

Times are ``time.time()`` seconds (CLOCK_REALTIME, the clock ROS stamps messages with), the same
clock for capture and publish times. A camera frame is stamped when ``read()`` returns (OpenCV has
no portable exposure time); a played file is stamped at its scheduled tick, before it is decoded,
so the decode counts in the latency as a driver's would.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import stat
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from ..atomic import retry_io
from ..formats import inputs
from ..formats.intrinsics import SourceError, camera_from_args, check_camera, frame_problem, load_calibration  # noqa: F401 (re-exported: the service's names)
from ..geometry import Camera
from ..images import DEFAULT_MAX_IMAGE_PIXELS, IMAGE_SUFFIXES, read_image
from ..log import get_logger

log = get_logger("sources")

VIDEO_SUFFIXES = {".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v", ".mjpeg", ".h264", ".h265"}


@dataclass
class Frame:
    index: int  # running count of frames the source delivered (0, 1, ...)
    name: str  # file name, or "camera:INDEX"
    capture_time: float  # time.time() seconds
    image: np.ndarray | None  # None when the frame could not be read (``error`` says why)
    error: str = ""
    path: Path | None = None  # drop-folder frames: the file to retire once its result is written
    stamp: float | None = None  # a recording's header stamp (seconds), for the record's ``stamp``


# --- the one-slot buffer -------------------------------------------------------------------------
class LatestFrame:
    """A slot, not a queue: ``put`` replaces (and counts as dropped) a frame nobody took."""

    def __init__(self):
        self._condition = threading.Condition()
        self._frame: Frame | None = None
        self._dropped_since_take = 0
        self.dropped_total = 0
        self._closed = False

    def put(self, frame: Frame) -> None:
        with self._condition:
            if self._frame is not None:
                self._dropped_since_take += 1
                self.dropped_total += 1
            self._frame = frame
            self._condition.notify()

    def close(self) -> None:
        """No more frames will come (a finite source ended); the one in the slot is still taken."""
        with self._condition:
            self._closed = True
            self._condition.notify()

    @property
    def closed(self) -> bool:
        with self._condition:
            return self._closed and self._frame is None

    def take(self, timeout: float) -> tuple[Frame | None, int]:
        """(the newest frame or None after ``timeout`` s, frames dropped since the last take)."""
        with self._condition:
            if self._frame is None and not self._closed:
                self._condition.wait(timeout)
            frame, self._frame = self._frame, None
            dropped = self._dropped_since_take if frame is not None else 0
            if frame is not None:
                self._dropped_since_take = 0
            return frame, dropped

    def empty(self) -> bool:
        with self._condition:
            return self._frame is None


# --- streams: a capture thread into the slot -----------------------------------------------------
class Source(Protocol):
    """What :class:`hierloc.serve.service.Service` asks of a frame source (cameras, played recordings,
    the drop folder; a test's fake). ``lock_path``: a file the service locks so that a second
    instance on the same source refuses to start (None: nothing to share); ``io_errors``: failed
    moves of retired frames; ``status``: one line for systemd's STATUS."""

    status: str
    lock_path: Path | None
    io_errors: int
    sequential: bool  # one camera's frames in time order (a tracker may follow them); False: unrelated frames

    @property
    def ended(self) -> bool: ...

    def start(self) -> "Source": ...

    def next_frame(self, timeout: float) -> tuple[Frame | None, int]:
        """The next frame and the frames dropped before it; ``(None, 0)`` after ``timeout`` s."""

    def retire(self, frame: Frame, ok: bool) -> None:
        """The frame's record was written: let it go (a drop-folder file is moved or deleted)."""

    def forget_pending(self) -> None:
        """Records cannot be written: offer the frames not retired again later."""

    def stop(self) -> None: ...


class StreamSource:
    """Base of the camera and file streams: a daemon thread runs ``_capture`` into the slot."""

    finite = False
    lock_path = None  # a stream is nobody else's
    io_errors = 0
    sequential = True  # a camera's or a recording's frames, in time order

    def __init__(self):
        self.slot = LatestFrame()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.status = "starting"
        self.failure: str | None = None  # why the capture stopped before the source's end
        self.delivered = 0
        self.max_pixels = DEFAULT_MAX_IMAGE_PIXELS  # features.max_image_pixels: checked on every frame

    def start(self) -> "StreamSource":
        self._thread = threading.Thread(target=self._run, name="hierloc-capture", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self._capture()
        except Exception as error:  # the capture thread must not die silently
            self.status = f"capture failed: {type(error).__name__}: {error}"
            self.failure = self.status  # the service exits non-zero: systemd must see a failed source
            log.error(f"source: {self.status}")
        finally:
            self.slot.close()

    def _deliver(self, frame: Frame) -> None:
        self.delivered += 1
        if frame.image is not None:
            # Every frame's size is checked before any work: a 20 MP frame never reaches the slot (issue 23).
            height, width = np.shape(frame.image)[:2] if np.ndim(frame.image) >= 2 else (0, 0)
            problem = inputs.size_problem(width, height, self.max_pixels)
            if problem:
                frame = replace(frame, image=None, error=problem)  # keeps the recording's stamp
        self.slot.put(frame)

    def next_frame(self, timeout: float) -> tuple[Frame | None, int]:
        return self.slot.take(timeout)

    @property
    def ended(self) -> bool:
        return self.slot.closed

    @property
    def dropped_total(self) -> int:
        return self.slot.dropped_total

    def retire(self, frame: Frame, ok: bool) -> None:
        """Streams keep nothing to retire."""

    def forget_pending(self) -> None:
        """Streams keep nothing pending."""

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


def has_backend(backend: int) -> bool:
    """Whether this OpenCV build can open captures with ``backend`` (cv2.CAP_*)."""
    try:
        return bool(cv2.videoio_registry.hasBackend(backend))
    except (AttributeError, cv2.error):
        return True  # an OpenCV too old to tell: let VideoCapture try (and the reopen loop report)


def _open_capture(spec: str):
    if spec.startswith("gst:"):
        return cv2.VideoCapture(spec[4:], cv2.CAP_GSTREAMER)
    if spec.startswith("v4l2:"):
        return cv2.VideoCapture(int(spec[5:]), cv2.CAP_V4L2)
    if spec.startswith("/dev/video"):
        return cv2.VideoCapture(spec, cv2.CAP_V4L2)
    return cv2.VideoCapture(spec)  # a video file (FFmpeg)


class CameraSource(StreamSource):
    """A live camera. Reopened with backoff (0.5 s doubling to 8 s) when it stops delivering."""

    def __init__(
        self, spec: str, open_capture=_open_capture, backoff_s: tuple[float, float] = (0.5, 8.0), max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    ):
        super().__init__()
        self.max_pixels = max_pixels
        self.spec = spec
        self._open = open_capture
        self.backoff_s = backoff_s
        self.reopens = 0

    def _capture(self) -> None:
        backoff = self.backoff_s[0]
        capture = None
        while not self._stop.is_set():
            if capture is None:
                capture = self._open(self.spec)
                if capture is None or not capture.isOpened():
                    self.status = f"camera {self.spec} unavailable, retrying in {backoff:.1f} s"
                    log.warning(f"source: {self.status}")
                    capture = None
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.backoff_s[1])
                    continue
                self.status = "camera open"
                log.info(f"source: camera {self.spec} open")
            ok, image = capture.read()
            if not ok or image is None:
                capture.release()
                capture = None
                self.reopens += 1
                self.status = f"camera {self.spec} lost, reopening in {backoff:.1f} s"
                log.warning(f"source: {self.status}")
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.backoff_s[1])
                continue
            backoff = self.backoff_s[0]
            self._deliver(Frame(self.delivered, f"camera:{self.delivered}", time.time(), image))
        if capture is not None:
            capture.release()


class PlayedSource(StreamSource):
    """Recorded frames played as a camera would deliver them: at ``rate`` Hz, or, with rate 0,
    each frame as soon as the previous one was taken (a replay that drops nothing)."""

    finite = True

    def __init__(self, rate: float, loop: bool = False):
        super().__init__()
        if not (rate >= 0 and np.isfinite(rate)):
            raise SourceError(f"--rate must be >= 0 Hz, got {rate}")
        self.rate = float(rate)
        self.loop = loop
        self.finite = not loop

    def _items(self):
        """Yield (name, reader) per frame, in order, once."""
        raise NotImplementedError

    def _capture(self) -> None:
        start = time.monotonic()
        tick = 0
        while not self._stop.is_set():
            count = 0
            for name, read in self._items():
                count += 1
                if self.rate > 0:
                    due = start + tick / self.rate
                    if self._stop.wait(max(0.0, due - time.monotonic())):
                        return
                else:
                    while not self.slot.empty():  # lockstep: wait until the service took the last one
                        if self._stop.wait(0.002):
                            return
                tick += 1
                capture_time = time.time()
                try:
                    image, error = read(), ""
                except (ValueError, OSError, cv2.error) as problem:
                    image, error = None, str(problem)
                self._deliver(Frame(self.delivered, name, capture_time, image, error))
                if self._stop.is_set():
                    return
            if not self.loop or count == 0:
                self.status = "ended" if count else "no frames"
                return


class ImageSequenceSource(PlayedSource):
    def __init__(self, paths: list[Path], rate: float, loop: bool = False, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS):
        super().__init__(rate, loop)
        self.paths = paths
        self.max_pixels = max_pixels
        self.status = f"playing {len(paths)} images at {rate:g} Hz"

    def _items(self):
        for path in self.paths:
            yield path.name, (lambda path=path: read_image(path, self.max_pixels))


class VideoFileSource(PlayedSource):
    def __init__(
        self, path: Path, rate: float | None, loop: bool = False, open_capture=_open_capture, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    ):
        self.path = path
        self._open = open_capture
        probe = open_capture(str(path))
        if not probe.isOpened():
            raise SourceError(f"{path}: cannot open the video (not a video, or no decoder)")
        fps = probe.get(cv2.CAP_PROP_FPS)
        width, height = probe.get(cv2.CAP_PROP_FRAME_WIDTH), probe.get(cv2.CAP_PROP_FRAME_HEIGHT)
        probe.release()
        size = inputs.size_problem(int(width or 0), int(height or 0), max_pixels)
        if size:  # refused before a frame is decoded (every frame is checked too: a stream may change size)
            raise SourceError(f"{path}: {size.replace('frame is', 'the video is')}")
        if rate is None:
            rate = fps if fps and np.isfinite(fps) and fps > 0 else 30.0
        super().__init__(rate, loop)
        self.max_pixels = max_pixels
        self.status = f"playing {path.name} at {rate:g} Hz"

    def _items(self):
        capture = self._open(str(self.path))
        try:
            index = 0
            while not self._stop.is_set():
                ok, image = capture.read()
                if not ok:
                    return
                yield f"{self.path.name}:{index}", (lambda image=image: image)
                index += 1
        finally:
            capture.release()


# --- the drop folder -----------------------------------------------------------------------------
def pending_frames(folder: Path) -> list[Path]:
    """Frames waiting in ``folder``, oldest first; a frame that vanishes while listed is skipped
    (dotfiles and temporary names are frames still being written)."""
    frames = []
    try:
        entries = list(os.scandir(folder))
    except OSError as error:
        log.warning(f"{folder}: cannot list ({error.strerror or error})")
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


class FolderSource:
    """The drop folder: every frame in arrival order (no dropping: the folder is the camera
    side's queue). A frame is retired (moved to ``done``, deleted, or moved to ``rejected``)
    only after its record was written by the durable outputs; I/O errors are retried, then the
    frame is left where it is (and not localized again) with the reason logged."""

    finite = False
    sequential = False  # dropped frames: each its own photo unless --stream says otherwise

    def __init__(
        self, watch: Path, done: Path | None = None, delete: bool = False, poll_s: float = 0.02, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    ):
        self.watch = Path(watch)
        self.done = Path(done) if done else self.watch / "done"
        self.delete = delete
        self.rejected = self.watch / "rejected"
        self.poll_s = poll_s
        self.max_pixels = max_pixels
        for folder in (self.watch, self.rejected, self.done):
            folder.mkdir(parents=True, exist_ok=True)
        self.status = f"watching {self.watch}"
        self.delivered = 0
        self.dropped_total = 0
        self.ended = False
        self.io_errors = 0
        self.retry_s = 0.05  # pause between tries of a failed move (grows with each try)
        self._pending: list[Path] = []
        self._stuck: set[str] = set()  # frames persisted but not retired (I/O error): not redone

    @property
    def lock_path(self) -> Path:
        """One service per drop folder: two would localize and retire the same frames."""
        return self.watch / ".hierloc-serve.lock"

    def start(self) -> "FolderSource":
        return self

    def stop(self) -> None:
        pass

    def forget_pending(self) -> None:
        """Look at the folder again next time (after a failed write, the frame is still there)."""
        self._pending = []

    def next_frame(self, timeout: float) -> tuple[Frame | None, int]:
        deadline = time.monotonic() + timeout
        while True:
            if not self._pending:
                self._pending = [f for f in pending_frames(self.watch) if f.name not in self._stuck]
            while self._pending:
                frame = self.frame_of(self._pending.pop(0))
                if frame is not None:
                    return frame, 0
            if time.monotonic() >= deadline:
                return None, 0
            time.sleep(min(self.poll_s, max(0.0, deadline - time.monotonic())))

    def frame_of(self, path: Path) -> Frame | None:
        """The frame in a file (None if it was taken away meanwhile: nothing to record)."""
        capture_time = time.time()
        try:
            image, error = read_image(path, self.max_pixels), ""
        except ValueError as problem:
            if not os.path.lexists(path):
                return None
            image, error = None, str(problem)
        frame = Frame(self.delivered, path.name, capture_time, image, error, path)
        self.delivered += 1
        return frame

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

    def retire(self, frame: Frame, ok: bool) -> None:
        path = frame.path
        if path is None:
            return
        if not ok:
            done = retry_io(f"{path}: moving to {self.rejected}", lambda: self._move(path, self.rejected), log, retry_s=self.retry_s)
        elif self.delete:
            done = retry_io(f"{path}: deleting", lambda: path.unlink(missing_ok=True), log, retry_s=self.retry_s)
        else:
            done = retry_io(f"{path}: moving to {self.done}", lambda: self._move(path, self.done), log, retry_s=self.retry_s)
        if not done and os.path.lexists(path):
            self.io_errors += 1
            self._stuck.add(path.name)  # its result is written: do not localize it again


# --- --source ------------------------------------------------------------------------------------
_SEQUENCE = re.compile(r"%0?(\d*)d")
#: the widest %0Nd an image sequence may have (a 64-bit frame number has 20 digits)
MAX_SEQUENCE_DIGITS = 20


def _sequence_paths(pattern: str) -> list[Path]:
    """``frames/%06d.png`` -> the existing files, by number."""
    path = Path(pattern)
    match = _SEQUENCE.search(path.name)
    if match is None or len(_SEQUENCE.findall(path.name)) != 1:
        raise SourceError(f"{pattern}: an image sequence needs one %d or %0Nd in the file name")
    width = match.group(1)
    if width and not 1 <= int(width) <= MAX_SEQUENCE_DIGITS:
        raise SourceError(f"{pattern}: %0{width}d: the number's width must be 1 to {MAX_SEQUENCE_DIGITS} digits")
    digits = rf"\d{{{int(width)}}}" if width else r"\d+"
    regex = re.compile(re.escape(path.name[: match.start()]) + f"({digits})" + re.escape(path.name[match.end() :]) + "$")
    folder = path.parent
    if not folder.is_dir():
        raise SourceError(f"{pattern}: folder {folder} not found")
    found = []
    for entry in folder.iterdir():
        m = regex.match(entry.name)
        if m:
            found.append((int(m.group(1)), entry))
    found = [(number, entry) for number, entry in found if _regular(entry)]
    if not found:
        raise SourceError(f"{pattern}: no file matches")
    return [p for _, p in sorted(found)]


def _regular(path: Path) -> bool:
    """Whether a played frame is a regular file (links followed): a FIFO, a socket or a device
    would block the capture thread on open, so it is skipped with a warning."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return True  # gone or unreadable: read_image reports it as that frame's error
    if stat.S_ISREG(mode):
        return True
    if not stat.S_ISDIR(mode):
        log.warning(f"{path}: not a regular file (a FIFO, socket or device); skipped")
    return False


def open_source(
    spec: str,
    rate: float | None = None,
    loop: bool = False,
    done: str | None = None,
    delete: bool = False,
    poll_s: float = 0.02,
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
    camera: Camera | None = None,
):
    """The source a ``--source`` text names (see the module doc); ``camera``: a bag's intrinsics
    instead of its camera_info topic."""
    if spec.startswith("bag:"):  # a ROS bag (issue 20)
        from .bagsource import BagSource  # the [ros] extra's reader, only for a bag

        return BagSource(spec, rate, loop, camera, max_pixels)
    if spec.startswith("watch:"):
        return FolderSource(Path(spec[6:]), Path(done) if done else None, delete, poll_s, max_pixels)
    if spec.startswith(("gst:", "v4l2:")) or spec.startswith("/dev/video"):
        if spec.startswith("v4l2:") and not spec[5:].isdigit():
            raise SourceError(f"{spec}: v4l2:N takes a device number")
        backend = (cv2.CAP_GSTREAMER, "GStreamer") if spec.startswith("gst:") else (cv2.CAP_V4L2, "V4L2")
        if not has_backend(backend[0]):
            raise SourceError(
                f"{spec}: this OpenCV ({cv2.__version__}) was built without {backend[1]} (the pip wheels have no "
                "GStreamer): use a V4L2 device, or an OpenCV built with it (deploy/README.md)"
            )
        return CameraSource(spec, max_pixels=max_pixels)
    path = Path(spec)
    if "%" in path.name:
        return ImageSequenceSource(_sequence_paths(spec), 10.0 if rate is None else rate, loop, max_pixels)
    if path.is_dir():
        images = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and _regular(p))
        if not images:
            raise SourceError(f"{path}: no images in this folder ({', '.join(sorted(IMAGE_SUFFIXES))})")
        return ImageSequenceSource(images, 10.0 if rate is None else rate, loop, max_pixels)
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        return VideoFileSource(path, rate, loop, max_pixels=max_pixels)
    if path.is_file():
        raise SourceError(f"{path}: not a video ({', '.join(sorted(VIDEO_SUFFIXES))}); for images give a folder or a %06d pattern")
    raise SourceError(
        f"{spec}: no such source (a camera /dev/videoN, v4l2:N or gst:PIPELINE; a video file; "
        "an image folder or frames/%06d.png; or watch:DIR)"
    )
