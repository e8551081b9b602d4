"""hierloc.log: the log level from -v / -q / --log-level, and the one stderr handler."""

import argparse
import logging

import pytest

from hierloc.log import add_log_arguments, get_logger, level_from_args, setup_logging


def parse(argv):
    parser = argparse.ArgumentParser()
    add_log_arguments(parser)
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    "argv, level",
    [
        ([], logging.INFO),
        (["-v"], logging.DEBUG),
        (["--verbose"], logging.DEBUG),
        (["-q"], logging.WARNING),
        (["--log-level", "error"], logging.ERROR),
    ],
)
def test_level_from_flags(argv, level):
    assert level_from_args(parse(argv)) == level


def test_flags_exclude_each_other(capsys):
    with pytest.raises(SystemExit):
        parse(["-v", "-q"])
    assert "not allowed with" in capsys.readouterr().err


def test_quiet_hides_info_and_keeps_warnings(capsys):
    try:
        setup_logging(level_from_args(parse(["-q"])))
        get_logger("test").info("an info line")
        get_logger("test").warning("a warning line")
        err = capsys.readouterr().err
        assert "a warning line" in err and "an info line" not in err
        setup_logging(level_from_args(parse(["-v"])))
        get_logger("test").debug("a debug line")
        assert "a debug line" in capsys.readouterr().err
    finally:
        setup_logging(logging.INFO)


@pytest.mark.parametrize(
    "program, argv, level",
    [
        ("hierloc", ["-q", "map", "info", "m"], logging.WARNING),
        ("hierloc", ["map", "info", "-q", "m"], logging.WARNING),
        ("hierloc", ["replay", "--map", "m", "--images", "i", "--out", "o", "-v"], logging.DEBUG),
        ("hierloc", ["map", "info", "m"], logging.INFO),
        ("hierloc", ["-v", "map", "info", "m"], logging.DEBUG),  # a verb without the flag keeps the program's
        ("hierloc-bench", ["scale", "-q"], logging.WARNING),
        ("hierloc-bench", ["scale", "--log-level", "error"], logging.ERROR),
    ],
)
def test_log_flags_after_the_verb(program, argv, level):
    """The README says every verb takes -q / -v / --log-level: before or after the verb."""
    from hierloc.bench.cli import build_parser as bench_parser
    from hierloc.cli.main import build_parser
    from hierloc.log import add_verb_log_arguments

    parser = build_parser() if program == "hierloc" else bench_parser()
    add_verb_log_arguments(parser)
    assert level_from_args(parser.parse_args(argv)) == level
