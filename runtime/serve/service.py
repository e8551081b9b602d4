"""``hierloc serve``: the long-running localization service for the robot (run by systemd).

Frames come from a :mod:`hierloc.serve.sources` source: a camera or a played recording (the newest
frame first: frames that arrive while one is localized are dropped and counted), or the drop
folder (every frame, in arrival order). Each frame's result is one schema-1 pose record
(:mod:`hierloc.formats.poses`) sent to every :mod:`hierloc.stream.outputs` output; a drop-folder frame is
retired (moved to ``done``, deleted, or moved to ``rejected``) only after the durable outputs
wrote its record.

Life cycle under systemd (``Type=notify``, datagrams to ``$NOTIFY_SOCKET``, no libsystemd):

* ``READY=1`` once the map, the model and the numba kernels are loaded and one warm-up frame has
  run; ``EXTEND_TIMEOUT_USEC=`` while a TensorRT engine may be built on the first start;
* ``WATCHDOG=1`` every loop, ``STATUS=`` (fps, localized share, dropped and bad frames, the
  setting, the source's state) every second, ``STOPPING=1`` on the way out;
* SIGTERM/SIGINT: the frame in flight is finished and written, then exit 0;
* SIGHUP: the profile is read again (and the map, if the map directory was replaced); a profile
  or map that fails to load is refused, the old one kept, and the reason logged. A SIGHUP during
  start-up (loading, warm-up) is kept and handled once serving starts, instead of ending the process.

A bad frame (unreadable, wrong size for the intrinsics, wrong depth or channels) is recorded as a
failure with its reason, counted and logged; the service never stops on input.

Durability (drop folder and ``jsonl:``): the output's torn last line is repaired on open; a
record is written (fsync'ed) before its frame is retired, and a frame whose record is already
the last line (stopped between the two) is retired without being localized again; I/O errors
are retried, then degrade (the frame stays, the service waits and tries again) instead of
ending the service; a lock on the folder and on each JSON-lines file makes a second instance
refuse to start; a map and profile that cannot localize at all (e.g. retrieval descriptors
that do not fit the model) are refused before READY: ``Localizer(...)`` raises, and READY is
sent only by :meth:`Service.run`. Images are read from bytes (OpenCV never sees a path) and
refused above ``features.max_image_pixels`` from their header, before decoding.
"""

from __future__ import annotations

import os
import signal
import time
from collections import deque
from pathlib import Path

import numpy as np

from ..formats.poses import encode
from ..images import DEFAULT_MAX_IMAGE_PIXELS
from ..localize.records import frame_record, setting_of
from ..log import get_logger
from ..stream.outputs import LatestOutput, Output
from .sources import Source, frame_problem
from .systemd import Notifier, StartupExtender, take_lock

log = get_logger("service")

MAX_REASON_CHARS = 2000  # a failed frame's reason, as it goes into the record and the journal


class Service:
    """The loop: a frame from the source -> localize -> a record to every output -> retire."""

    #: the longest wait between tries while records cannot be written (disk full)
    max_backoff_s = 5.0

    def __init__(
        self,
        localizer,
        camera,
        source: Source,
        outputs: list[Output],
        *,
        notify=None,
        reload=None,
        status_interval_s: float = 1.0,
        inputs: tuple = (),
    ):
        """``source``: where frames come from (:func:`hierloc.serve.sources.open_source`); ``outputs``:
        where records go (:func:`hierloc.stream.outputs.open_output`), durable ones written first.
        ``reload``: called on SIGHUP, returns a new localizer or raises (the old one is kept).
        ``inputs``: other inputs the loop reads from (the odometry socket), closed with it.
        Takes the source's and the outputs' locks (a second instance refuses to start) and opens
        the outputs; :meth:`close` (run by :meth:`run` on the way out) gives them back."""
        self.localizer = localizer
        self.camera = camera
        self.source = source
        self.inputs = list(inputs)
        # Durable outputs first: a record reaches the socket only once it is on disk.
        self.outputs = sorted(outputs, key=lambda o: not o.durable)
        # Two outputs on one file lose records (a --latest replacing the log): refused here too (issue 23).
        from ..formats.inputs import check_outputs

        files = [(repr(o), o.path) for o in self.outputs if o.path is not None]
        check_outputs(files, replaced=tuple(repr(o) for o in self.outputs if o.replaces))
        self._locks = []
        try:
            for holder in [source, *self.outputs]:
                if holder.lock_path is not None:
                    self._locks.append(take_lock(holder.lock_path))
            for output in self.outputs:
                output.open()
        except BaseException:
            self.close()
            raise
        durable = [o for o in self.outputs if o.durable]
        self._last_record = durable[0].last_record if durable else None
        self.persist_failed = False
        self._io_retry_s = 0.05
        self.notify = notify or Notifier()
        self.reloader = reload
        self.status_interval_s = status_interval_s
        self.stopping = False
        self.reload_requested = False
        self.frames = 0
        self.localized = 0
        self.failed_frames = 0  # frames that never reached a pose estimate (bad input, errors)
        self.dropped = 0
        self.write_errors = 0
        self.dropped_outputs = []  # outputs that broke while serving (standard output closed)
        self._publish_times: deque[float] = deque(maxlen=64)
        self._last_status = 0.0

    @property
    def io_retry_s(self) -> float:
        """The pause between tries of a failed write or move (grows with each try)."""
        return self._io_retry_s

    @io_retry_s.setter
    def io_retry_s(self, value: float) -> None:
        self._io_retry_s = value
        for holder in [self.source, *self.outputs]:
            if hasattr(holder, "retry_s"):
                holder.retry_s = value

    @property
    def io_errors(self) -> int:
        return self.write_errors + self.source.io_errors

    @property
    def undelivered(self) -> int:
        """Records some output did not deliver (no reader on a socket, a broken output), all outputs together."""
        return sum(o.lost for o in [*self.outputs, *self.dropped_outputs])

    def close(self) -> None:
        for output in self.outputs:
            output.close()
        for handle in self._locks:
            handle.close()
        self._locks = []
        for held in self.inputs:
            held.close()
        self.inputs = []

    # --- signals ----------------------------------------------------------------------------
    def stop(self, *_):
        self.stopping = True

    def request_reload(self, *_):
        self.reload_requested = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)
        signal.signal(signal.SIGHUP, self.request_reload)

    def _reload(self) -> None:
        self.reload_requested = False
        if self.reloader is None:
            log.warning("SIGHUP: nothing to reload")
            return
        self.notify("RELOADING=1")
        try:
            localizer = self.reloader()
        except Exception as error:  # a bad profile or map must not stop a running robot
            log.error(f"reload refused, keeping profile {self.localizer.profile.name!r}: {error}")
        else:
            old, self.localizer = self.localizer, localizer
            close = getattr(old, "close", None)  # its prior worker thread and ONNX sessions
            if callable(close):
                close()
            log.info(f"reloaded: profile {localizer.profile.name!r}, setting {setting_of(localizer)[0]}")
        self.notify("READY=1")

    # --- one frame --------------------------------------------------------------------------
    def process(self, frame, dropped: int = 0) -> dict | None:
        """Localize one frame, write its record, then retire the frame. None: a drop-folder
        frame whose record could not be written (it stays and is tried again later) or whose
        record was already written."""
        if isinstance(frame, (str, os.PathLike)):  # a drop-folder file, given by its path
            frame = self.source.frame_of(Path(frame))
            if frame is None:
                return None
        last, self._last_record = self._last_record, None
        if frame.path is not None and last is not None and last.get("name") == frame.name:
            # Its record is the last line already (stopped between writing and retiring).
            reason = str(last.get("reason", ""))
            self.source.retire(frame, ok=not reason.startswith(("error:", "bad frame:")))
            return None
        localized = None
        profile = getattr(self.localizer, "profile", None)  # its max_image_pixels may change on SIGHUP
        max_pixels = profile.features.max_image_pixels if profile is not None else DEFAULT_MAX_IMAGE_PIXELS
        problem = frame.error or frame_problem(frame.image, self.camera, max_pixels)
        reason = f"bad frame: {problem}"[:MAX_REASON_CHARS] if problem else ""
        if not problem:
            try:
                if getattr(self.localizer, "tracks", False):  # a stream's tracker: the frames' capture times
                    localized = self.localizer.localize(frame.image, self.camera, stamp=frame.capture_time)
                else:
                    localized = self.localizer.localize(frame.image, self.camera)
            except Exception as error:  # a bad frame must never stop the robot's localization
                reason = f"error: {type(error).__name__}: {error}"[:MAX_REASON_CHARS]
        if reason:
            self.failed_frames += 1
            # The first bad frames, then one in a hundred: a misconfigured camera must not flood the journal.
            if self.failed_frames <= 10 or self.failed_frames % 100 == 0:
                log.warning(f"frame {frame.index} ({frame.name}): {reason} ({self.failed_frames} bad so far)")
        # the one record of every program (hierloc.localize.records), with a recording's header stamp (issue 20)
        try:
            record = frame_record(self.localizer, frame.index, frame.name, frame.capture_time, localized, reason, dropped, frame.stamp)
        except Exception as error:  # a result that cannot be recorded is the frame's failure, not the service's
            reason = f"error: {type(error).__name__}: {error}"[:MAX_REASON_CHARS]
            record = frame_record(self.localizer, frame.index, frame.name, frame.capture_time, None, reason, dropped, frame.stamp)
        data = encode(record)
        persisted = True
        for output in list(self.outputs):
            if not persisted and frame.path is not None:
                break  # the frame stays in the folder: its record goes out when it is written
            try:
                output.send(data)
            except OSError as error:
                self.write_errors += 1
                persisted = persisted and not output.durable
                log.error(f"output {output!r}: cannot write the record of {frame.name} ({error})")
            if output.broken:  # it will not come back: reported once, dropped; the others go on
                self.outputs.remove(output)
                self.dropped_outputs.append(output)
                log.error(f"output {output!r} dropped: {output.broken}; the other outputs go on")
        for output in self.outputs:  # the live view (outputs.FoxgloveOutput): the frame and its matches, off this path
            observe = getattr(output, "observe", None)
            if observe is not None:
                observe(frame.image, localized, record, self.localizer)
        self.persist_failed = not persisted
        if not persisted:
            if frame.path is not None:
                return None
        else:
            self.source.retire(frame, ok=not reason)
        self.frames += 1
        self.dropped += dropped
        self.localized += bool(record["success"])
        self._publish_times.append(record["publish_time"])
        return record

    # --- the loop ---------------------------------------------------------------------------
    def status_line(self) -> str:
        times = self._publish_times
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
        share = self.localized / self.frames if self.frames else 0.0
        s, context = setting_of(self.localizer)
        tracking = f", {self.localizer.tracking_share:.0%} tracked" if getattr(self.localizer, "tracks", False) else ""
        return (
            f"{fps:.1f} fps, {self.frames} frames, {share:.0%} localized{tracking}, {self.dropped} dropped, "
            f"{self.failed_frames} bad, {self.undelivered} undelivered; N={s['num_prior_frames']} eps={s['epsilon']:g} "
            f"profile={context['profile']}; source: {self.source.status}"
        )

    def _maybe_status(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_status >= self.status_interval_s:
            self._last_status = now
            self.notify(f"STATUS={self.status_line()}")

    def run(self, max_frames: int = 0, idle_exit_s: float = 0.0) -> int:
        self.source.start()
        self.notify("READY=1")
        self._maybe_status(force=True)
        log.info(f"serving: source {self.source.status}, outputs {', '.join(map(repr, self.outputs)) or 'none'}")
        idle_since = time.monotonic()
        backoff = 0.0
        try:
            while not self.stopping:
                self.notify("WATCHDOG=1")
                if self.reload_requested:
                    self._reload()
                frame, dropped = self.source.next_frame(timeout=0.1)
                if frame is None:
                    if self.source.ended:
                        log.info("source ended")
                        break
                    if idle_exit_s and time.monotonic() - idle_since > idle_exit_s:
                        break
                    self._maybe_status()
                    continue
                idle_since = time.monotonic()
                self.process(frame, dropped)
                if self.persist_failed and frame.path is not None:
                    # Records cannot be written (disk full?): keep the frames, wait, try again.
                    backoff = min(max(backoff * 2, 0.1), self.max_backoff_s)
                    self.source.forget_pending()
                    self._maybe_status()
                    time.sleep(backoff)
                    continue
                backoff = 0.0
                self._maybe_status()
                if max_frames and self.frames >= max_frames:
                    break
        finally:
            self._maybe_status(force=True)
            self.notify("STOPPING=1")
            self.source.stop()
            self.close()
            log.info(
                f"stopped after {self.frames} frames ({self.localized} localized, {self.dropped} dropped, "
                f"{self.failed_frames} bad, {self.io_errors} I/O errors, {self.undelivered} records not delivered)"
            )
        failure = getattr(self.source, "failure", None)
        if failure and not self.stopping:  # a source that broke is a failed run, not a finished one
            log.error(f"the source failed ({failure}); exit status 1")
            return 1
        return 0


# --- the command -----------------------------------------------------------------------------------
def _map_identity(path: Path) -> tuple:
    """Changes when the map directory is replaced (Map.save renames a new directory in)."""
    manifest = Path(path) / "manifest.json"
    try:
        stat = manifest.stat()
    except OSError:
        return ()
    return (stat.st_ino, stat.st_mtime_ns, stat.st_size)


def serve_profile(args):
    """The profile with the command line's overrides (kept across SIGHUP reloads)."""
    from ..config import load_profile

    profile = load_profile(args.profile)
    if args.prior:
        profile = profile.replace(localizer={"prior": args.prior})
    from ..localize.governor import budget_profile

    return budget_profile(profile, getattr(args, "budget", None), getattr(args, "device", None))


def warm_localizer(map, profile, camera, stream: bool = False, odometry=None):
    """A localizer, warm: numba kernels compiled or loaded, one blank frame through the network;
    ``stream``: wrapped in a :class:`~hierloc.stream.tracking.Tracker` (its kernels compiled too),
    predicting from ``odometry`` (:mod:`hierloc.serve.odometry`) where it has measurements."""
    from ..localize.localizer import Localizer
    from ..threads import configure_threads

    configure_threads(profile, stream=stream)
    localizer = Localizer(map, profile)  # raises (before READY) when the map and profile cannot localize
    localizer.localize(np.zeros((camera.height, camera.width), np.uint8), camera)
    localizer.profiler.reset()
    if stream:
        from ..stream.tracking import Tracker

        return Tracker(localizer, odometry=odometry)
    return localizer


def tracks_source(args, profile, source) -> bool:
    """``--stream`` / ``--no-stream``, else the profile's ``stream.enabled`` for a camera or a
    played sequence; the drop folder's frames stay independent unless asked."""
    if getattr(args, "stream", None) is not None:
        return bool(args.stream)
    return bool(profile.stream.enabled) and source.sequential


def _tensorrt_in_use(profile) -> bool:
    """Whether the first start may build TensorRT engines: the retrieval network's, or XFeat's
    (both run under the same providers, hierloc.features.inference)."""
    import onnxruntime as ort

    networks = profile.localizer.prior == "retrieval" or profile.features.kind == "xfeat"
    return networks and "tensorrt" in profile.retrieval.providers and "TensorrtExecutionProvider" in ort.get_available_providers()


def serve(args) -> int:
    """``hierloc serve`` (see the module doc)."""
    # A SIGHUP while the map and model load (seconds) would end the process (its default action):
    # it is remembered, and the profile is read again once serving starts (issue 23).
    hangups: list[int] = []
    previous = signal.signal(signal.SIGHUP, lambda *_: hangups.append(1))
    try:
        service = _start_service(args)
    except BaseException:
        signal.signal(signal.SIGHUP, previous)
        raise
    service.install_signal_handlers()
    service.reload_requested = service.reload_requested or bool(hangups)
    return service.run(args.max_frames, args.idle_exit)


#: the bounds of serve's numbers: a drop folder looked at least hourly, an idle exit within 30
#: days, 10^12 frames (years at 10 kHz), a played rate up to 10 kHz, a frame budget up to a minute
MAX_POLL_S = 3600.0
MAX_WAIT_S = 30 * 86400.0
MAX_FRAMES = 10**12
MAX_RATE_HZ = 10_000.0
MAX_BUDGET_MS = 60_000.0


def check_serve_arguments(args, specs: list[str]) -> None:
    """Every number in range and every output usable, before anything loads (:mod:`hierloc.formats.inputs`)."""
    from ..formats.inputs import argument_paths, check_number, check_outputs, source_path, writable_file_problem

    # every count and time bounded, the bound in the message (issue 28)
    check_number(args.poll, "--poll", 0, MAX_POLL_S, strict=True)
    check_number(args.idle_exit, "--idle-exit", 0, MAX_WAIT_S)
    check_number(args.max_frames, "--max-frames", 0, MAX_FRAMES)
    if args.rate is not None:
        check_number(args.rate, "--rate", 0, MAX_RATE_HZ)
    if getattr(args, "budget", None) is not None:
        check_number(args.budget, "--budget", 0, MAX_BUDGET_MS, strict=True)
    if getattr(args, "allow_remote", False) and not any(spec.startswith("udp:") for spec in specs):
        raise ValueError("--allow-remote lets a udp: output send off this machine: give it with --output udp:HOST:PORT")
    files = [(f"--output {spec}", Path(spec.partition(":")[2])) for spec in specs if spec.partition(":")[0] in ("jsonl", "unix")]
    if args.latest:
        problem = writable_file_problem(Path(args.latest))
        if problem:
            raise ValueError(f"--latest {args.latest}: {problem}")
        files.append(("--latest", Path(args.latest)))
    odometry = getattr(args, "odometry", None)
    if odometry and odometry.startswith("unix:"):  # hierloc binds (and unlinks a stale socket at) this path
        files.append(("--odometry", Path(odometry[5:])))
    source = getattr(args, "source", None)
    watch = getattr(args, "watch", None) or (source[6:] if source and source.startswith("watch:") else None)
    source_file = None if watch else source_path(source)  # a bag (file or ROS 2 folder), a video, a frame folder
    read = (
        [("--map", Path(args.map))]
        + ([("--source", source_file)] if source_file is not None else [])
        + argument_paths(args, ("--calibration", "--profile", "--device"))
        + ([("--watch", Path(watch))] if watch else [])
    )
    if watch:  # the drop folder's own outputs: --done (a --done that is the folder itself would redo every frame forever)
        files.append(("--done", Path(args.done) if getattr(args, "done", None) else Path(watch) / "done"))
        files.append(("the rejected folder", Path(watch) / "rejected"))
    # a frame folder may receive an output (frames are found by suffix); a ROS 2 bag folder may not
    open_folders = ("--watch",) + (() if (source or "").startswith("bag:") else ("--source",))
    check_outputs(files, read, replaced=("--latest",), open_folders=open_folders)


def initial_pose_argument(args):
    """``--initial-pose`` as a 4x4 world_from_camera (None without it), checked before anything loads."""
    if getattr(args, "initial_pose", None) is None:
        return None
    from .odometry import parse_initial_pose

    return parse_initial_pose(args.initial_pose)


def _start_service(args) -> Service:
    from ..map import Map
    from ..options import refuse_unread, serve_mode
    from ..stream.outputs import open_output
    from .sources import camera_from_args, open_source

    refuse_unread(args, "serve", serve_mode(args))
    notify = Notifier()
    from_bag = (args.source or "").startswith("bag:") and not (args.camera or args.calibration)
    camera = None if from_bag else camera_from_args(args.camera, args.calibration)  # a bag has its camera_info
    specs = list(args.output or [])
    if args.out:
        specs.insert(0, f"jsonl:{args.out}")
    if not specs:
        raise ValueError("no output: give --output jsonl:PATH, unix:PATH, udp:HOST:PORT, foxglove:[HOST:]PORT or stdout (repeatable)")
    if bool(args.source) == bool(args.watch):
        raise ValueError("give the frames once: --source SOURCE or --watch DIR")
    check_serve_arguments(args, specs)
    initial_pose = initial_pose_argument(args)
    source_spec = args.source or f"watch:{args.watch}"
    profile = serve_profile(args)
    source = open_source(source_spec, args.rate, args.loop, args.done, args.delete, args.poll, profile.features.max_image_pixels, camera)
    camera = camera or source.camera
    outputs = [open_output(spec, args.allow_remote) for spec in specs]
    if args.latest:
        outputs.append(LatestOutput(args.latest))

    map_path = Path(args.map)
    odometry = None
    if getattr(args, "odometry", None):
        if not tracks_source(args, profile, source):
            raise ValueError("--odometry predicts a tracked stream's poses: not with --no-stream, stream.enabled false or the drop folder")
        from .odometry import open_odometry

        odometry = open_odometry(args.odometry)
    if initial_pose is not None and not tracks_source(args, profile, source):  # refused before the map loads
        raise ValueError("--initial-pose starts a tracked stream: not with --no-stream, stream.enabled false or the drop folder")
    try:
        with StartupExtender(notify, _tensorrt_in_use(profile)):
            loaded = {"identity": _map_identity(map_path), "map": Map.load(map_path)}
            localizer = warm_localizer(loaded["map"], profile, camera, tracks_source(args, profile, source), odometry)
        if initial_pose is not None:
            localizer.set_initial_pose(initial_pose)
        if getattr(localizer, "tracks", False):
            log.info("tracking the stream (stream.enabled; --no-stream localizes every frame on its own)")
        # The service owns the odometry socket from here and closes it when its loop ends: closing it
        # on the way out of this function lost every datagram (a merge regression, issue 27).
        return _service(args, notify, camera, source, outputs, map_path, loaded, localizer, odometry)
    except BaseException:
        if odometry is not None:
            odometry.close()
        raise


def _service(args, notify, camera, source, outputs, map_path, loaded, localizer, odometry) -> Service:
    """The :class:`Service` of :func:`serve`, with its SIGHUP reload (the odometry input is kept)."""
    from ..map import Map

    def reload():
        new_profile = serve_profile(args)
        identity = _map_identity(map_path)
        map = loaded["map"]
        if identity != loaded["identity"]:
            log.info(f"the map at {map_path} changed: loading it again")
            map = Map.load(map_path)
        new = warm_localizer(map, new_profile, camera, tracks_source(args, new_profile, source), odometry)
        loaded.update(identity=identity, map=map)
        return new

    return Service(localizer, camera, source, outputs, notify=notify, reload=reload, inputs=(odometry,) if odometry else ())
