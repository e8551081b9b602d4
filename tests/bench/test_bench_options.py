"""Every flag a ``hierloc-bench`` verb accepts changes what it does or is refused (:mod:`hierloc.bench.options`),
and every verb imports and prints its help. The refusals come before any work: the paths here need not exist."""

import argparse
import importlib
import json

import pytest

from hierloc.bench import main
from hierloc.bench.cli import build_parser

VERBS = {
    "retrieval", "localize", "scale", "latency", "baselines", "results", "compare", "concurrency", "calibrate", "budget", "soak",
    "features", "synthetic", "recording", "sfm", "tracking", "build-scale", "view", "live", "grow", "map-scale",
}  # fmt: skip

DATA = ["--map", "no-map", "--images", "no-images", "--queries", "no-queries.txt"]  # concurrency's and calibrate's inputs
TINY_SCALE = ["scale", "--keyframes", "30", "--points", "600", "--num-prior", "5", "--place-points", "100", "--epsilon", "0"]
TINY_SCALE += ["--rule", "ratio", "--queries", "50", "--frames", "1", "--load-repeats", "0"]


def _verb_parsers() -> dict[str, argparse.ArgumentParser]:
    subparsers = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(subparsers.choices)


def test_every_verb_imports_its_module_and_prints_its_help(capsys):
    """A verb whose module cannot import, or whose parser breaks, fails here (a past regression: bench verbs that could not import)."""
    parsers = _verb_parsers()
    assert set(parsers) == VERBS
    for verb, parser in parsers.items():
        func = parser.get_default("func")
        assert getattr(importlib.import_module(func.__module__), func.__name__) is func, verb
        with pytest.raises(SystemExit) as exited:
            main([verb, "--help"])
        assert exited.value.code == 0, verb
        assert f"hierloc-bench {verb}" in capsys.readouterr().out, verb


def test_the_console_script_prints_a_verbs_help():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "hierloc.bench.cli", "recording", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "--steps" in done.stdout, done.stderr


def test_every_rule_names_options_of_its_verb():
    """A rule naming an option its verb lacks would never refuse anything."""
    from hierloc.bench.options import RULES

    parsers = _verb_parsers()
    for verb, rules in RULES.items():
        options = {a.dest for a in parsers[verb]._actions if a.option_strings}
        defaults = argparse.Namespace(**{a.dest: a.default for a in parsers[verb]._actions})
        named = {dest for dests, _, _ in rules(defaults) for dest in dests}
        assert named and named <= options, (verb, named - options)


def _nordland(tmp_path):
    for season in ("summer", "winter"):
        (tmp_path / "nordland" / season).mkdir(parents=True)
    return str(tmp_path / "nordland")


def _colmap(tmp_path):
    (tmp_path / "scene" / "map").mkdir(parents=True)
    return str(tmp_path / "scene")


REFUSED = [
    # (argv, the flag named): each accepted and ignored before
    (["localize", "no-data", "--prior", "all", "--num-prior", "5"], "--num-prior"),
    ([*TINY_SCALE, "--direct-points", "--direct-frames", "2"], "--direct-frames"),
    ([*TINY_SCALE, "--direct-points", "--budget-ms", "50"], "--budget-ms"),
    ([*TINY_SCALE, "--direct-points", "300", "--direct-frames", "0"], "--direct-points"),
    (["baselines", "no-data", "--map", "no-map", "--save-map", "kept"], "--save-map"),
    (["concurrency", *DATA, "--gt", "no-gt.txt"], "--gt"),
    (["concurrency", *DATA, "--threshold", "0.1"], "--threshold"),
    (["calibrate", *DATA, "--out", "d.yaml", "--threshold", "0.1"], "--threshold"),
    (["calibrate", *DATA, "--out", "d.yaml", "--gt", "no-gt.txt", "--stream-frames", "0", "--flow-rung"], "--flow-rung"),
    (["recording", "no-data", "--steps", "memory", "--map-kind", "sqlite3"], "--map-kind"),
    (["recording", "no-data", "--steps", "maps,memory", "--replay-kind", "mcap"], "--replay-kind"),
    (["recording", "no-data", "--steps", "maps", "--prior", "all"], "--prior"),
    (["recording", "no-data", "--steps", "memory", "--compressed"], "--compressed"),
    (["recording", "no-data", "--steps", "memory", "--profile", "paper"], "--profile"),
    (["recording", "no-data", "--steps", "maps", "--soak-messages", "5"], "--soak-messages"),
    (["tracking", "no-data", "--segment", "0", "--jump", "5"], "--jump"),
    (["view", "--map", "no-map", "--keyframes", "10"], "--keyframes"),
    (["view", "--map", "no-map", "--points", "10"], "--points"),
    (["grow", "no-data", "--merge-sfm", "--adjust", "end"], "--adjust"),
    (["grow", "no-data", "--merge-sfm", "--repeats", "3"], "--repeats"),
    (["retrieval", "no-data", "--methods", "thumbnail", "--student", "x.onnx"], "--student"),
    (["retrieval", "no-data", "--methods", "student_fp32", "--student-int8", "x.onnx"], "--student-int8"),
    (["retrieval", "no-data", "--methods", "thumbnail", "--input-sizes", "288x384"], "--input-sizes"),
    (["retrieval", "no-data", "--methods", "thumbnail", "--teacher", "t.npz"], "--teacher"),
    (["retrieval", "no-data", "--methods", "thumbnail", "--baseline", "b.onnx"], "--baseline"),
    (["retrieval", "no-data", "--methods", "thumbnail", "--profile", "paper"], "--profile"),
    (["retrieval", "no-data", "--methods", "thumbnail", "votes"], "--methods"),  # votes needs --map
    (["retrieval", "no-data", "--methods", "thumbnail", "fused"], "--methods"),  # fused needs a network method
    (["retrieval", "no-data", "--methods", "thumbnail", "no-such-method"], "--methods"),
    (["retrieval", "{colmap}", "--methods", "thumbnail", "--nordland-step", "2"], "--nordland-step"),
    (["retrieval", "{nordland}", "--methods", "thumbnail", "--max-distance", "3"], "--max-distance"),
    (["retrieval", "{nordland}", "--methods", "thumbnail", "--map", "no-map"], "--map"),
]


@pytest.mark.parametrize("argv, flag", REFUSED, ids=[f"{argv[0]} {flag}" for argv, flag in REFUSED])
def test_a_flag_the_run_would_ignore_is_refused_in_one_line(argv, flag, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # any output (calibrate's d.yaml) would land here
    folders = {"colmap": _colmap(tmp_path), "nordland": _nordland(tmp_path)}
    argv = [a.format(**folders) for a in argv]
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "\n" not in err and flag in err and err.endswith("refused") and f"{argv[0]}: " in err, err
    assert captured.out == "" and not (tmp_path / "d.yaml").exists()  # before any work: no report, nothing written


def test_results_refuses_data_when_every_dataset_is_generated(tmp_path, monkeypatch, capsys):
    """``--data`` is where the shared datasets are: with only generated ones it is refused (the sequence is not rendered)."""
    import hierloc.bench.results

    def dataset_root(*args, **kwargs):
        raise AssertionError("went for a dataset (synthetic_long: rendered it) before refusing --data")

    monkeypatch.setattr(hierloc.bench.results, "dataset_root", dataset_root)
    assert main(["results", "--out", str(tmp_path), "--datasets", "synthetic_long", "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "results: --data: only with a dataset of the shared data" in err and "refused" in err
    assert not (tmp_path / "RESULTS.md").exists()


def test_recording_refuses_unknown_steps_and_replays_without_maps(capsys):
    assert main(["recording", "no-data", "--steps", "maps,replays"]) == 2
    assert "--steps 'maps,replays': comma-separated steps of maps, replay, reading, memory" in capsys.readouterr().err
    assert main(["recording", "no-data", "--steps", "replay"]) == 2  # no maps to replay on: neither the step nor a --work
    assert "give it, or the step maps" in capsys.readouterr().err


def test_scale_times_direct_frames_above_frames(capsys):
    """``scale --direct-frames`` more than ``--frames`` times that many direct frames (they stopped at --frames)."""
    assert main([*TINY_SCALE, "--direct-points", "300", "--direct-frames", "2", "--budget-ms", "1000"]) == 0
    runs = {r["set"]: r for r in json.loads(capsys.readouterr().out)["runs"]}
    assert runs["place"]["frames"] == 1 and runs["direct"]["frames"] == 2


def test_tracking_jump_zero_plays_the_segments_back_to_back():
    """``--jump 0`` is a spliced run whose segments follow each other (it ran no spliced stream); ``--segment 0`` none."""
    from hierloc.bench.tracking import spliced_order

    assert spliced_order(7, 3, 0) == [(i, i) for i in range(7)]
    assert spliced_order(7, 0, 5) == []


def test_sfm_replays_with_the_profile_it_built_with(monkeypatch, tmp_path):
    """``sfm --profile``: the recall replays use it too (they ran the default profile)."""
    import hierloc.stream.replay
    from hierloc.bench.sfm import _recall

    seen = {}

    def replay(map_path, images, out, **kwargs):
        seen.update(kwargs)
        out.write_text(json.dumps({"success": True, "position_error_m": 0.01}) + "\n")
        return {"localized": 1, "queries": 1}

    monkeypatch.setattr(hierloc.stream.replay, "replay", replay)
    report = _recall(tmp_path / "map", tmp_path, tmp_path / "poses.jsonl", (0.05,), "paper")
    assert seen["profile"] == "paper" and report["recall"] == {"0.05m": 1.0}
