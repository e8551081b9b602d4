"""``hierloc-bench``: timing and accuracy reports, one verb per report.

Speed is measured here, never in unit tests. Every report names the machine it ran on and
quotes medians (and ratios measured in the same run). The JSON report is the output (stdout);
progress is logged to stderr.
"""

from __future__ import annotations

import argparse
import sys

from ..cli.run import run_command
from ..log import add_log_arguments
from . import (
    baselines,
    budget,
    build_scale,
    compare,
    features,
    grow,
    latency,
    live,
    localizer,
    map_scale,
    recording,
    results,
    retrieval,
    sequence,
    sfm,
    stream,
    tracking,
    view,
)
from .options import record_defaults


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hierloc-bench", description=__doc__)
    add_log_arguments(parser)
    verbs = parser.add_subparsers(dest="verb", required=True)
    retrieval.add_parsers(verbs)
    localizer.add_parsers(verbs)
    latency.add_parsers(verbs)
    baselines.add_parsers(verbs)
    results.add_parsers(verbs)
    compare.add_parsers(verbs)
    budget.add_parsers(verbs)
    stream.add_parsers(verbs)
    features.add_parsers(verbs)
    sequence.add_parsers(verbs)
    recording.add_parsers(verbs)
    sfm.add_parsers(verbs)
    tracking.add_parsers(verbs)
    build_scale.add_parsers(verbs)
    view.add_parsers(verbs)
    live.add_parsers(verbs)
    grow.add_parsers(verbs)
    map_scale.add_parsers(verbs)
    record_defaults(parser)  # every option's default, so that a verb refuses the options it does not read (bench/options.py)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
