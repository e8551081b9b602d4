"""The flag matrix (issue 27 item 1): every option of ``map build``, ``replay``, ``serve``,
``evaluate`` and ``calibrate`` either changes what its mode does (a test passes it) or is refused
with a one-line reason. The table is :data:`hierloc.options.READS`; a new option the table does not
place, or one no test passes, fails here."""

import argparse
import ast
import re
from pathlib import Path

import pytest

from hierloc.cli.main import build_parser
from hierloc.cli.main import main as hierloc_main
from hierloc.options import ALWAYS, READS, given_options, refuse_unread

TESTS = Path(__file__).parents[1]

#: the options whose presence picks the mode: giving one switches modes, it is never "unread"
SELECTORS = {"map build": {"sfm", "bag", "trajectory"}, "replay": {"bag"}, "serve": {"watch", "source"}}

#: the arguments that select each mode (paths need not exist: refusals come before any work)
MODE_ARGS = {
    ("map build", "--colmap"): ["map", "build", "--colmap", "M", "--images", "I", "--out", "O"],
    ("map build", "--bag"): ["map", "build", "--bag", "B", "--image-topic", "/i", "--poses", "tf:a:b", "--out", "O"],
    ("map build", "--trajectory"): ["map", "build", "--images", "I", "--trajectory", "T", "--trajectory-format", "tum", "--out", "O"],
    ("map build", "--images --sfm"): ["map", "build", "--images", "I", "--sfm", "--out", "O"],
    ("map build", "--bag --sfm"): ["map", "build", "--bag", "B", "--image-topic", "/i", "--sfm", "--out", "O"],
    ("replay", "--images"): ["replay", "--map", "M", "--images", "I", "--out", "O"],
    ("replay", "--bag"): ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O"],
    ("serve", "from a camera"): ["serve", "--map", "M", "--camera", "PINHOLE 64 48 50 50 32 24", "--source", "v4l2:0", "--out", "O"],
    ("serve", "from a played recording"): ["serve", "--map", "M", "--camera", "PINHOLE 64 48 50 50 32 24", "--source", "F", "--out", "O"],
    ("serve", "from the drop folder"): ["serve", "--map", "M", "--camera", "PINHOLE 64 48 50 50 32 24", "--watch", "W", "--out", "O"],
}


def _verb_parsers() -> dict[str, argparse.ArgumentParser]:
    def subs(parser):
        return next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))

    verbs = subs(build_parser())
    return {
        "map build": subs(verbs["map"])["build"],
        "replay": verbs["replay"],
        "serve": verbs["serve"],
        "evaluate": verbs["evaluate"],
        "calibrate": verbs["calibrate"],
    }


def _options(parser) -> dict[str, argparse.Action]:
    """dest -> action of every option but help and logging (the first action of a shared dest)."""
    options = {}
    for action in parser._actions:
        if action.option_strings and action.dest != "help" and action.dest not in ALWAYS:
            options.setdefault(action.dest, action)
    return options


def _other_value(action: argparse.Action) -> list[str]:
    """Command-line words that give ``action`` a value other than its default."""
    flag = max(action.option_strings, key=len)
    if action.nargs == 0:  # store_true / store_false / store_const
        return [flag]
    if action.choices:
        return [flag, next(c for c in action.choices if c != action.default)]
    return [flag, "7" if action.type in (int, float) else "x"]


def test_the_table_places_every_option_of_every_moded_verb():
    parsers = _verb_parsers()
    for verb in ("map build", "replay", "serve"):
        options = set(_options(parsers[verb]))
        modes = [reads for (v, _), reads in READS.items() if v == verb]
        read_somewhere = set().union(*modes)
        assert read_somewhere <= options | ALWAYS, f"{verb}: the table names options the parser lacks: {read_somewhere - options}"
        assert options <= read_somewhere, f"{verb}: options no mode reads (accepted and ignored everywhere): {options - read_somewhere}"


@pytest.mark.parametrize("verb, mode", sorted(MODE_ARGS))
def test_every_option_a_mode_does_not_read_is_refused_naming_it(verb, mode, capsys):
    parser = _verb_parsers()[verb]
    unread = [a for dest, a in _options(parser).items() if dest not in READS[(verb, mode)] and dest not in SELECTORS[verb]]
    assert unread or mode == "--trajectory", f"{verb} {mode}: expected options it does not read"
    for action in unread:
        capsys.readouterr()
        words = [*MODE_ARGS[(verb, mode)], *_other_value(action)]
        assert hierloc_main(words) == 2, words
        err = capsys.readouterr().err.strip()
        flag = max(action.option_strings, key=len)
        assert "\n" not in err and flag in err and "refused" in err and f"{verb} {mode}" in err, (words, err)


def test_an_option_at_its_default_is_not_refused():
    args = argparse.Namespace(option_defaults={"rate": (None, "--rate"), "loop": (False, "--loop")}, rate=None, loop=False)
    assert given_options(args) == {}
    refuse_unread(args, "serve", "from a camera")  # nothing given: nothing refused
    args.loop = True
    assert given_options(args) == {"loop": "--loop"}
    with pytest.raises(ValueError, match=r"^serve from a camera: --loop does nothing here: a camera does not end; refused$"):
        refuse_unread(args, "serve", "from a camera")


#: this file's tests that pass every option to refuse it: they observe no option's effect
MATRIX_TESTS = {"test_every_option_a_mode_does_not_read_is_refused_naming_it", "test_an_option_at_its_default_is_not_refused"}


def _flags_passed_by_tests() -> set[str]:
    """Every ``--flag`` string constant in the test files (what the tests pass), but this file's
    tables and matrix tests."""
    found = set()
    for path in TESTS.rglob("test_*.py"):
        tree = ast.parse(path.read_text())
        if path.name == Path(__file__).name:
            tree = ast.Module([n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name not in MATRIX_TESTS], [])
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                found.update(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", node.value))
    return found


def test_every_option_a_verb_reads_is_passed_by_some_test():
    """An option read by a mode must be exercised by a test (which observes what it changes): the
    three merge regressions of issue 27 (--odometry, replay --bag --stream, --sfm --freak) were
    options no test passed."""
    passed = _flags_passed_by_tests()
    missing = {}
    for verb, parser in _verb_parsers().items():
        for dest, action in _options(parser).items():
            flags = set(action.option_strings)
            if not flags & passed:
                missing.setdefault(verb, []).append(max(action.option_strings, key=len))
    assert not missing, f"options no test passes: {missing}"


# --- options that reach their stage (the stage's own tests observe what each one does) -------------
class _Reached(Exception):
    pass


def _capture(monkeypatch, module, name):
    """Replace ``module.name`` by a function that records its arguments and stops the command."""
    import importlib

    seen = {}

    def fake(*args, **kwargs):
        seen.update(args=args, kwargs=kwargs)
        raise ValueError("reached")

    monkeypatch.setattr(importlib.import_module(module), name, fake)
    return seen


def test_map_build_freak_reaches_every_builder(monkeypatch, tmp_path):
    """``--freak`` sets ``build.freak`` for the COLMAP build and for ``--sfm`` (which ignored it, issue 27)."""
    seen = _capture(monkeypatch, "hierloc.build.builder", "build_map_from_colmap")
    for freak in ([], ["--freak"]):
        assert hierloc_main(["map", "build", "--colmap", "M", "--images", "I", "--out", str(tmp_path / "m"), *freak]) == 2
        assert seen["args"][2].build.freak is bool(freak)
    pytest.importorskip("pycolmap")
    seen = _capture(monkeypatch, "hierloc.build.sfm", "build_sfm_maps")
    for freak in ([], ["--freak"]):
        assert hierloc_main(["map", "build", "--images", str(tmp_path), "--sfm", "--out", str(tmp_path / "m"), *freak]) == 2
        assert seen["args"][1].build.freak is bool(freak)


def test_map_build_sfm_options_reach_the_reconstruction(monkeypatch, tmp_path):
    pytest.importorskip("pycolmap")
    seen = _capture(monkeypatch, "hierloc.build.sfm", "build_sfm_maps")
    argv = ["map", "build", "--images", str(tmp_path), "--sfm", "--out", str(tmp_path / "m"), "--camera-per-image", "--sequential", "3"]
    argv += ["--retrieval-pairs", "5", "--exhaustive-max", "9", "--min-pair-matches", "12", "--align", "a.txt", "--align-max-error", "0.5"]
    assert hierloc_main(argv) == 2
    options = seen["args"][2]
    assert (options.camera_per_image, options.sequential, options.retrieval_pairs, options.exhaustive_max) == (True, 3, 5, 9)
    assert (options.min_pair_matches, options.align, options.align_max_error) == (12, "a.txt", 0.5)


def test_map_build_bag_camera_info_topic_reaches_the_build(monkeypatch, tmp_path):
    seen = _capture(monkeypatch, "hierloc.build.recording", "build_map_from_bag")
    argv = ["map", "build", "--bag", "B", "--image-topic", "/i", "--poses", "tf:a:b", "--out", str(tmp_path / "m")]
    assert hierloc_main([*argv, "--camera-info-topic", "/cam/info"]) == 2
    assert seen["args"][4] == "/cam/info"


def test_serve_delete_reaches_the_drop_folder(monkeypatch, tmp_path):
    seen = _capture(monkeypatch, "hierloc.serve.sources", "open_source")
    (tmp_path / "w").mkdir()
    argv = ["serve", "--map", str(tmp_path / "m"), "--camera", "PINHOLE 64 48 50 50 32 24", "--watch", str(tmp_path / "w")]
    for delete in ([], ["--delete"]):
        assert hierloc_main([*argv, "--out", str(tmp_path / "o.jsonl"), *delete]) == 2
        assert seen["args"][4] is bool(delete)


def test_serve_allow_remote_without_a_udp_output_is_refused(tmp_path, capsys):
    argv = ["serve", "--map", str(tmp_path / "m"), "--camera", "PINHOLE 64 48 50 50 32 24", "--source", str(tmp_path)]
    assert hierloc_main([*argv, "--out", str(tmp_path / "o.jsonl"), "--allow-remote"]) == 2
    assert "--allow-remote lets a udp: output send off this machine" in capsys.readouterr().err
