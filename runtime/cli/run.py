"""The one ``main`` of hierloc's command lines (``hierloc``, ``hierloc-bench``, ``hierloc-export``):
parse, set up the one logger, run the verb; expected failures end in one log line and status 2."""

from __future__ import annotations

import argparse

from ..formats.inputs import finite_arguments
from ..log import MAX_ERROR_CHARS, add_verb_log_arguments, get_logger, level_from_args, setup_logging


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None, errors: tuple = (ValueError, OSError)) -> int:
    """The one ``main`` of hierloc's command lines: parse, set up logging, run ``args.func``.
    Expected failures (bad input files, bad profiles) end with one log line and status 2."""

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
