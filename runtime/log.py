"""One logger for hierloc: ``logging.getLogger("hierloc")`` and its children (``hierloc.build.builder``,
``hierloc.serve.service``, ...), one format, set up once by the command-line entry points.

A library user who never calls :func:`setup_logging` gets Python's default (warnings and errors
on stderr). What a command produces (a report, a map summary, JSON lines) is its output on
stdout; everything said along the way is a log record on stderr.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

LOGGER_NAME = "hierloc"
FORMAT = "%(name)s %(levelname)s: %(message)s"
LEVELS = ("debug", "info", "warning", "error")
MAX_ERROR_CHARS = 2000  # longest error line a command prints


def get_logger(name: str | None = None) -> logging.Logger:
    """``hierloc`` or its child ``hierloc.NAME``."""
    return logging.getLogger(f"{LOGGER_NAME}.{name}" if name else LOGGER_NAME)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is now (pytest and callers may swap it)."""

    def __init__(self):
        super().__init__()

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ assigns one; the property decides
        pass


def add_log_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log-level``/``-v``/``-q`` on ``parser`` and on every verb below it, so that they may
    stand before or after the verb (``hierloc -q replay ...`` and ``hierloc replay -q ...``)."""
    _log_group(parser, None)


def _log_group(parser: argparse.ArgumentParser, default) -> None:
    # A verb's copies default to SUPPRESS: a value given before the verb is not reset by it.
    group = parser.add_mutually_exclusive_group()
    flag = {} if default is None else {"default": default}
    group.add_argument("--log-level", choices=LEVELS, help="log level on stderr (default: info)", **flag)
    group.add_argument("-v", "--verbose", action="store_true", help="same as --log-level debug", **flag)
    group.add_argument("-q", "--quiet", action="store_true", help="same as --log-level warning", **flag)


def add_verb_log_arguments(parser: argparse.ArgumentParser) -> None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for verb in dict.fromkeys(action.choices.values()):  # aliases map to the same parser
                if not any("--log-level" in a.option_strings for a in verb._actions):
                    _log_group(verb, argparse.SUPPRESS)
                add_verb_log_arguments(verb)


def level_from_args(args: argparse.Namespace) -> int:
    if getattr(args, "verbose", False):
        return logging.DEBUG
    if getattr(args, "quiet", False):
        return logging.WARNING
    return getattr(logging, (getattr(args, "log_level", None) or "info").upper())


def setup_logging(level: int = logging.INFO) -> logging.Logger:
    """Install the one stderr handler on the ``hierloc`` logger (replacing one set up before)."""
    logger = get_logger()
    for handler in list(logger.handlers):
        if isinstance(handler, _StderrHandler):
            logger.removeHandler(handler)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter(FORMAT))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
    return logger


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None, errors: tuple = (ValueError, OSError)) -> int:
    """The one ``main`` of hierloc's command lines: parse, set up logging, run ``args.func``.
    Expected failures (bad input files, bad profiles) end with one log line and status 2."""
    from .formats.inputs import finite_arguments

    add_verb_log_arguments(parser)
    finite_arguments(parser)  # every float argument of every verb refuses nan and inf (issue 23)
    args = parser.parse_args(argv)
    setup_logging(level_from_args(args))
    try:
        return int(args.func(args) or 0)
    except errors as error:
        # Capped: a message built from a hostile file must not flood the journal.
        message = str(error)
        if len(message) > MAX_ERROR_CHARS:
            message = message[: MAX_ERROR_CHARS - 20] + " ... (cut short)"
        get_logger().error("%s", message)
        return 2
    except KeyboardInterrupt:
        return 130


class Progress:
    """Progress of a loop: a redrawn bar on a terminal; otherwise an INFO line every ``every``
    items (and at the end), so that a log file or the journal gets a few lines, not a bar."""

    def __init__(self, total: int, label: str, enabled: bool = True, every: int | None = None, logger: logging.Logger | None = None):
        self.total, self.label = total, label
        self.enabled = enabled and total > 0
        self.every = every or max(1, total // 10)
        self.logger = logger or get_logger()
        self.count, self.start = 0, time.perf_counter()
        self.tty = sys.stderr.isatty()

    def update(self, step: int = 1, note: str = "") -> None:
        self.count += step
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        done = self.count >= self.total
        if self.tty:
            width = 30
            filled = width * min(self.count, self.total) // self.total
            line = f"{self.label}: [{'#' * filled}{'.' * (width - filled)}] {self.count}/{self.total} {elapsed:.1f}s {note}"
            print("\r" + line.rstrip(), end="\n" if done else "", file=sys.stderr, flush=True)
        elif done or self.count % self.every < step:
            self.logger.info("%s: %d/%d, %.1f s%s", self.label, self.count, self.total, elapsed, f", {note}" if note else "")
