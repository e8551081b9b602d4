"""Where the service's pose records go (``hierloc serve --output``, repeatable).

* ``jsonl:PATH``: appended, flushed and fsync'ed per record (a power cut loses at most the record
  in flight; a torn last line is repaired when the file is opened again);
* ``unix:PATH``: one datagram per record to a ``SOCK_DGRAM`` socket bound at PATH by the consumer
  (the ROS 2 bridge, ``deploy/ros2/hierloc_bridge.py``); never blocks: with no reader, or a full
  socket buffer, the record is dropped for that output and counted;
* ``udp:HOST:PORT``: one datagram per record; loopback only, unless ``--allow-remote``;
* ``stdout``: one line per record (journald under systemd);
* ``foxglove:[HOST:]PORT``: the live view (:mod:`hierloc.stream.live`, the extra ``[live]``): a Foxglove
  WebSocket server on HOST (default 127.0.0.1; loopback only, unless ``--allow-remote``, as udp:)
  publishing the pose, the trajectory, the frame with its matched keypoints and the place's points.

Every output is checked when it is opened (:func:`open_output`: the socket path's length and
folder, a writable file, an open standard output), so a spec that cannot work is refused at
start, not dropped record by record. An output that breaks while serving (standard output closed)
sets ``broken``: the service reports it, drops it and goes on with the others. Every record an
output did not deliver is counted in ``lost``.

Records are :mod:`hierloc.formats.poses` schema 1.
"""

from __future__ import annotations

import errno
import ipaddress
import json
import os
import socket
import sys
from pathlib import Path
from typing import Protocol

from ..atomic import retry_io, write_bytes_atomic
from ..formats import inputs
from ..log import get_logger

log = get_logger("outputs")


class OutputError(ValueError):
    """An ``--output`` that cannot be used."""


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
            log.warning(f"{path}: cut a torn last line ({size - complete} bytes) left by an interrupted write")
        tail = tail[: complete - end] if complete > end else b""
    last = tail.rstrip(b"\n").rsplit(b"\n", 1)[-1]
    try:
        record = json.loads(last)
    except (ValueError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) else None


class Output(Protocol):
    """What :class:`hierloc.serve.service.Service` asks of an output. ``durable``: the record is on
    disk once ``send`` returns (the service writes durable outputs first and retires a drop-folder
    frame only after them); ``lock_path``: a file the service locks (one writer per file; None:
    nothing to lock); ``last_record``: a durable output's last record when opened (None
    otherwise), so a frame whose record is already written is not localized again; ``send``
    raises OSError when the record could not be written; ``sent``/``lost`` count records;
    ``broken``: why it will never take a record again ("" while it works: the service drops it);
    ``path``: the file it writes (None: none), ``replaces``: it replaces that file with each record
    (so no other output may share it)."""

    durable: bool
    path: Path | None
    replaces: bool
    lock_path: Path | None
    last_record: dict | None
    sent: int
    lost: int
    broken: str

    def open(self) -> None: ...

    def send(self, data: bytes) -> None: ...

    def close(self) -> None: ...


class VolatileOutput:
    """The defaults of an output that keeps nothing: not durable, no lock, no last record."""

    durable = False
    path = None
    replaces = False
    lock_path = None
    last_record = None
    broken = ""

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass


class JsonlOutput:
    """Durable: the service writes here first and retires a drop-folder frame only after."""

    durable = True
    replaces = False

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._handle = None
        self.last_record = None
        self.retry_s = 0.05  # pause between tries of a failed append (grows with each try)
        self.sent = 0
        self.lost = 0
        self.broken = ""

    @property
    def lock_path(self) -> Path:
        return self.path.with_name(f".{self.path.name}.lock")

    def open(self) -> None:
        """Repair the tail and open for appending (after the service took the lock)."""
        if self._handle is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.last_record = repair_torn_tail(self.path)
            self._handle = open(self.path, "ab")

    def send(self, data: bytes) -> None:
        """Append one record durably, retrying; a failed append is cut back so no line is torn.
        Raises OSError when it keeps failing (disk full)."""
        self.open()
        start = self._handle.tell()

        def append():
            try:
                self._handle.write(data)
                self._handle.flush()
                os.fsync(self._handle.fileno())
            except OSError:
                try:
                    self._handle.seek(0, os.SEEK_END)
                    self._handle.truncate(start)
                except OSError:
                    pass
                raise

        if not retry_io(f"{self.path}: writing a record", append, log, retry_s=self.retry_s):
            self.lost += 1
            raise OSError(errno.EIO, f"{self.path}: record not written")
        self.sent += 1

    def close(self) -> None:
        if self._handle is not None and not self._handle.closed:
            self._handle.close()

    def __repr__(self) -> str:
        return f"jsonl:{self.path}"


class LatestOutput(VolatileOutput):
    """``--latest``: a file replaced atomically with the newest record."""

    replaces = True

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.sent = 0
        self.lost = 0
        self.broken = ""

    def send(self, data: bytes) -> None:
        if retry_io(f"{self.path}: replacing", lambda: write_bytes_atomic(self.path, data), log):
            self.sent += 1
        else:
            self.lost += 1

    def __repr__(self) -> str:
        return f"latest:{self.path}"


class _DatagramOutput(VolatileOutput):
    def __init__(self, family: int, address):
        self.address = address
        self._socket = socket.socket(family, socket.SOCK_DGRAM)
        self._socket.setblocking(False)  # a slow or absent consumer never stalls localization
        self.sent = 0
        self.lost = 0
        self.broken = ""
        self._last_error = None
        self._failing = False

    def send(self, data: bytes) -> None:
        try:
            self._socket.sendto(data, self.address)
            self.sent += 1
            self._failing = False
        except OSError as error:
            self.lost += 1
            # Log the first of a run of failures (no reader yet, buffer full), not every frame;
            # an error without an errno ("AF_UNIX path too long") is logged too.
            if not self._failing or error.errno != self._last_error:
                log.warning(f"output {self!r}: record not delivered ({error.strerror or error}); counting until it recovers")
            self._failing = True
            self._last_error = error.errno

    def close(self) -> None:
        self._socket.close()


class UnixOutput(_DatagramOutput):
    def __init__(self, path: str):
        problem = inputs.unix_socket_problem(path)
        if problem:
            raise OutputError(f"unix:{path}: {problem}")
        super().__init__(socket.AF_UNIX, path)

    def __repr__(self) -> str:
        return f"unix:{self.address}"


class UdpOutput(_DatagramOutput):
    def __init__(self, host: str, port: int, allow_remote: bool = False):
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as error:
            raise OutputError(f"udp:{host}:{port}: cannot resolve {host!r} ({error.strerror})") from None
        family, _, _, _, address = infos[0]
        if not ipaddress.ip_address(address[0]).is_loopback and not allow_remote:
            raise OutputError(
                f"udp:{host}:{port}: {address[0]} is not a loopback address; poses would leave this machine "
                "unauthenticated: pass --allow-remote to send them anyway"
            )
        super().__init__(family, address)
        self.host = host

    def __repr__(self) -> str:
        return f"udp:{self.host}:{self.address[1]}"


def stdout_problem() -> str:
    """Why standard output cannot take records ("" when it can): closed (``>&-``), or not a file."""
    stream = sys.stdout
    if stream is None or getattr(stream, "closed", False) or not hasattr(stream, "buffer"):
        return "standard output is closed"  # Python sets sys.stdout to None when started with fd 1 closed
    try:
        descriptor = stream.fileno()
    except (OSError, ValueError):
        return ""  # not a file descriptor (an in-memory stream): writable all the same
    try:
        os.fstat(descriptor)
    except OSError:
        return "standard output is closed"
    return ""


class StdoutOutput(VolatileOutput):
    def __init__(self):
        self.sent = 0
        self.lost = 0
        self.broken = ""

    def send(self, data: bytes) -> None:
        if self.broken:
            self.lost += 1
            return
        try:
            sys.stdout.buffer.write(data)
            sys.stdout.buffer.flush()
            self.sent += 1
        except BrokenPipeError:
            self.lost += 1  # no reader now (a pipe's consumer restarting): counted, kept
        except (OSError, ValueError, AttributeError) as error:
            self.lost += 1
            if isinstance(error, OSError) and error.errno == errno.EPIPE:
                return
            # Closed under us (EBADF, a closed file object): it will not come back.
            self.broken = stdout_problem() or f"cannot write ({getattr(error, 'strerror', None) or error})"

    def __repr__(self) -> str:
        return "stdout"


class FoxgloveOutput(VolatileOutput):
    """``foxglove:[HOST:]PORT``: the live view. ``send`` counts; :meth:`observe` (the service calls it
    after the records went out) hands the frame to :class:`hierloc.stream.live.LiveView`, off the frame's
    path. ``sent``: records offered while a viewer was subscribed; ``lost``: frames the view dropped
    because its worker was still busy (a slow viewer); without a viewer nothing is done or counted."""

    def __init__(self, host: str, port: int, allow_remote: bool = False):
        from .live import foxglove_problem

        problem = foxglove_problem()
        if problem:
            raise OutputError(f"foxglove:{host}:{port}: {problem}")
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except socket.gaierror as error:
            raise OutputError(f"foxglove:{host}:{port}: cannot resolve {host!r} ({error.strerror})") from None
        address = infos[0][4][0]
        if not ipaddress.ip_address(address).is_loopback and not allow_remote:
            raise OutputError(
                f"foxglove:{host}:{port}: {address} is not a loopback address; the camera's images would be served "
                "unauthenticated to the network: pass --allow-remote to serve them anyway"
            )
        from .live import LiveView

        self.view = LiveView(address, port)
        self.host = host
        self.sent = 0
        self.lost = 0
        self.broken = ""

    def open(self) -> None:
        if self.view._server is None:
            try:
                self.view.start()
            except Exception as error:  # the SDK's bind error (port in use)
                raise OutputError(f"foxglove:{self.host}:{self.view.port}: cannot serve ({error})") from None

    def send(self, data: bytes) -> None:
        pass  # the record goes out with its frame in observe()

    def observe(self, image, result, record: dict, localizer=None) -> None:
        before = self.view.dropped
        map = getattr(localizer, "map", None) or getattr(getattr(localizer, "localizer", None), "map", None)  # a Tracker wraps one
        if self.view.offer(image, result, record, map):
            self.sent += 1
            self.lost += self.view.dropped - before

    def close(self) -> None:
        self.view.stop()

    def __repr__(self) -> str:
        return f"foxglove:{self.host}:{self.view.port}"


def open_output(spec: str, allow_remote: bool = False):
    if spec == "stdout":
        problem = stdout_problem()
        if problem:
            raise OutputError(f"--output stdout: {problem}; give another output (jsonl:PATH, unix:PATH, udp:HOST:PORT)")
        return StdoutOutput()
    kind, _, rest = spec.partition(":")
    if not rest:
        raise OutputError(f"--output {spec!r}: expected jsonl:PATH, unix:PATH, udp:HOST:PORT, foxglove:[HOST:]PORT or stdout")
    if kind == "jsonl":
        problem = inputs.writable_file_problem(Path(rest))
        if problem:
            raise OutputError(f"--output {spec!r}: {rest} {problem}")
        return JsonlOutput(rest)
    if kind == "unix":
        return UnixOutput(rest)
    if kind == "udp":
        host, _, port = rest.rpartition(":")
        host = host.strip("[]")  # udp:[::1]:5005
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise OutputError(f"--output {spec!r}: expected udp:HOST:PORT with a port in 1..65535")
        return UdpOutput(host, int(port), allow_remote)
    if kind == "foxglove":
        host, _, port = rest.rpartition(":")
        host = host.strip("[]") or "127.0.0.1"
        if not port.isdigit() or not 0 <= int(port) < 65536:
            raise OutputError(f"--output {spec!r}: expected foxglove:PORT or foxglove:HOST:PORT with a port in 0..65535 (0: any free port)")
        return FoxgloveOutput(host, int(port), allow_remote)
    raise OutputError(f"--output {spec!r}: unknown kind {kind!r}; use jsonl:, unix:, udp:, foxglove: or stdout")
