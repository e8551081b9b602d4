"""The flag matrix (issue 27 item 1): every option of every ``hierloc`` verb either changes what its
mode does (a test passes it) or is refused with a one-line reason. The tables are
:data:`hierloc.options.READS` (what each mode of ``map build``, ``map update``, ``replay`` and ``serve``
reads) and :data:`hierloc.options.NEEDS` (an option that does something only with another one); a new
option the table does not place, a new case no test refuses, or an option no test passes, fails here."""

import argparse
import ast
import re
from pathlib import Path

import pytest

from hierloc.cli.main import build_parser
from hierloc.cli.main import main as hierloc_main
from hierloc.options import (
    ALWAYS,
    NEEDS,
    READS,
    given_options,
    map_build_mode,
    map_update_mode,
    refuse_unread,
    replay_mode,
    serve_mode,
)

TESTS = Path(__file__).parents[1]

#: the options whose presence picks the mode: giving one switches modes, it is never "unread"
SELECTORS = {
    "map build": {"sfm", "bag", "trajectory"},
    "map update": {"images", "bag", "no_stream"},
    "replay": {"bag"},
    "serve": {"watch", "source"},
}
#: the modes that read every option of their verb (but the selectors)
READS_EVERY_OPTION = {("map build", "--trajectory"), ("map update", "--bag")}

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
    ("map update", "--images"): ["map", "update", "M", "--images", "I", "--out", "O"],
    ("map update", "--images --no-stream"): ["map", "update", "M", "--images", "I", "--out", "O", "--no-stream"],
    ("map update", "--bag"): ["map", "update", "M", "--bag", "B", "--image-topic", "/i", "--out", "O"],
    ("map update", "--bag --no-stream"): ["map", "update", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--no-stream"],
}


def _verb_parsers() -> dict[str, argparse.ArgumentParser]:
    def subs(parser):
        return next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))

    verbs = subs(build_parser())
    map_verbs = {f"map {name}": parser for name, parser in subs(verbs["map"]).items()}
    return {**map_verbs, **{name: verbs[name] for name in ("demo", "replay", "serve", "evaluate", "calibrate")}}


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
    for verb in SELECTORS:
        options = set(_options(parsers[verb]))
        modes = [reads for (v, _), reads in READS.items() if v == verb]
        read_somewhere = set().union(*modes)
        assert read_somewhere <= options | ALWAYS, f"{verb}: the table names options the parser lacks: {read_somewhere - options}"
        assert options <= read_somewhere, f"{verb}: options no mode reads (accepted and ignored everywhere): {options - read_somewhere}"


@pytest.mark.parametrize("verb, mode", sorted(MODE_ARGS))
def test_every_option_a_mode_does_not_read_is_refused_naming_it(verb, mode, capsys):
    parser = _verb_parsers()[verb]
    unread = [a for dest, a in _options(parser).items() if dest not in READS[(verb, mode)] and dest not in SELECTORS[verb]]
    assert unread or (verb, mode) in READS_EVERY_OPTION, f"{verb} {mode}: expected options it does not read"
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


#: (verb, option) of :data:`NEEDS` -> (arguments where the others leave it nothing to do: refused, before
#: any work; the same with the other option it needs: not refused)
NEEDS_ARGS = {
    ("map build", "camera_info_topic"): (
        [
            "map",
            "build",
            "--bag",
            "B",
            "--image-topic",
            "/i",
            "--poses",
            "tf:a:b",
            "--out",
            "O",
            "--camera-info-topic",
            "/c",
            "--camera",
            "C",
        ],
        ["map", "build", "--bag", "B", "--image-topic", "/i", "--poses", "tf:a:b", "--out", "O", "--camera-info-topic", "/c"],
    ),
    ("map build", "workers"): (
        ["map", "build", "--colmap", "M", "--images", "I", "--out", "O", "--executor", "ray", "--workers", "2", "--ray-address", "auto"],
        ["map", "build", "--colmap", "M", "--images", "I", "--out", "O", "--executor", "ray", "--workers", "2"],
    ),
    ("map build", "units"): (
        ["map", "build", "--images", "I", "--sfm", "--out", "O", "--units", "feet"],
        ["map", "build", "--images", "I", "--sfm", "--out", "O", "--units", "feet", "--align", "A"],
    ),
    ("map build", "align_max_error"): (
        ["map", "build", "--images", "I", "--sfm", "--out", "O", "--align-max-error", "0.5"],
        ["map", "build", "--images", "I", "--sfm", "--out", "O", "--align-max-error", "0.5", "--align", "A"],
    ),
    ("map import-colmap", "workers"): (
        [
            "map",
            "import-colmap",
            "S",
            "--database",
            "D",
            "--images",
            "I",
            "--out",
            "O",
            "--executor",
            "ray",
            "--workers",
            "2",
            "--ray-address",
            "auto",
        ],
        ["map", "import-colmap", "S", "--database", "D", "--images", "I", "--out", "O", "--executor", "ray", "--workers", "2"],
    ),
    ("map import-kapture", "workers"): (
        ["map", "import-kapture", "K", "--out", "O", "--executor", "ray", "--workers", "2", "--ray-address", "auto"],
        ["map", "import-kapture", "K", "--out", "O", "--executor", "ray", "--workers", "2"],
    ),
    ("map update", "camera_info_topic"): (
        ["map", "update", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--camera-info-topic", "/c", "--calibration", "C"],
        ["map", "update", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--camera-info-topic", "/c"],
    ),
    ("map update", "workers"): (
        ["map", "update", "M", "--images", "I", "--out", "O", "--executor", "ray", "--workers", "1", "--ray-address", "auto"],
        ["map", "update", "M", "--images", "I", "--out", "O", "--executor", "ray", "--workers", "1"],
    ),
    ("map update", "stop_after_failures"): (
        ["map", "update", "M", "--images", "I", "--out", "O", "--max-rounds", "1", "--stop-after-failures", "3"],
        ["map", "update", "M", "--images", "I", "--out", "O", "--max-rounds", "2", "--stop-after-failures", "3"],
    ),
    ("map view", "truth"): (
        ["map", "view", "M", "--out", "v.html", "--truth", "T"],
        ["map", "view", "M", "--out", "v.html", "--truth", "T", "--poses", "P"],
    ),
    ("map view", "color_by"): (
        ["map", "view", "M", "--out", "v.html", "--max-points", "0", "--color-by", "height"],
        ["map", "view", "M", "--out", "v.html", "--max-points", "10", "--color-by", "height"],
    ),
    ("replay", "camera_info_topic"): (
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--camera-info-topic", "/c", "--camera", "C"],
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--camera-info-topic", "/c"],
    ),
    ("replay", "out_bag_tf"): (
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--out-bag-tf"],
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--out-bag-tf", "--out-bag", "X"],
    ),
    ("replay", "extrinsics"): (
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--extrinsics", "E"],
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--extrinsics", "E", "--gt", "tf:a:b"],
    ),
    ("replay", "max_pose_gap"): (
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--max-pose-gap", "0.5"],
        ["replay", "--map", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--max-pose-gap", "0.5", "--gt", "tf:a:b"],
    ),
    ("serve", "done"): (
        ["serve", "--map", "M", "--camera", "PINHOLE 64 48 50 50 32 24", "--watch", "W", "--out", "O", "--done", "D", "--delete"],
        ["serve", "--map", "M", "--camera", "PINHOLE 64 48 50 50 32 24", "--watch", "W", "--out", "O", "--done", "D"],
    ),
}

#: the verbs of several modes: (arguments) -> the mode
MODE_OF = {"map build": map_build_mode, "map update": map_update_mode, "replay": replay_mode, "serve": serve_mode}


def test_every_case_of_needs_is_exercised():
    assert set(NEEDS_ARGS) == set(NEEDS)


@pytest.mark.parametrize("verb, dest", sorted(NEEDS_ARGS))
def test_an_option_the_others_leave_nothing_to_do_is_refused_naming_it(verb, dest, capsys):
    refused, accepted = NEEDS_ARGS[(verb, dest)]
    action = _options(_verb_parsers()[verb])[dest]
    flag = max(action.option_strings, key=len)
    capsys.readouterr()
    assert hierloc_main(refused) == 2, refused
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and flag in err and "refused" in err and NEEDS[(verb, dest)][1] in err, (refused, err)
    args = build_parser().parse_args(accepted)  # with the option it needs: nothing refused (what it does: the stage's tests)
    mode = MODE_OF[verb](args) if verb in MODE_OF else None
    assert flag in given_options(args).values()
    refuse_unread(args, verb, mode)


def test_map_update_frame_interval_without_the_stream_only_with_the_keyframe_time_rule(monkeypatch, tmp_path):
    """``--no-stream --frame-interval``: refused (each frame alone, nothing reads the interval), but where
    the profile's keyframe rule has a time gap (``build.keyframe_max_gap_s``) that spaces the frames
    whose names carry no time: then it reaches the update's profile. A bag's frames carry their stamps."""
    seen = _capture(monkeypatch, "hierloc.build.update_cli", "update_map")
    base, images = _update_inputs(tmp_path)
    argv = ["map", "update", str(base), "--images", str(images), "--camera", CAMERA, "--out", str(tmp_path / "o")]
    gap = tmp_path / "gap.yaml"
    gap.write_text("base: default\nbuild:\n  keyframe_max_gap_s: 1.0\n")
    assert hierloc_main([*argv, "--no-stream", "--frame-interval", "0.3"]) == 2 and not seen
    assert hierloc_main([*argv, "--no-stream", "--frame-interval", "0.3", "--profile", str(gap)]) == 2
    profile = seen["args"][3]
    assert profile.stream.frame_interval_s == 0.3 and not profile.stream.enabled
    bag = ["map", "update", "M", "--bag", "B", "--image-topic", "/i", "--out", "O", "--no-stream", "--frame-interval", "0.3"]
    with pytest.raises(ValueError, match="a bag's frames carry their stamps"):
        refuse_unread(build_parser().parse_args(bag), "map update", map_update_mode(build_parser().parse_args(bag), True))


#: this file's tests that pass every option to refuse it: they observe no option's effect
MATRIX_TESTS = {
    "test_every_option_a_mode_does_not_read_is_refused_naming_it",
    "test_an_option_at_its_default_is_not_refused",
    "test_an_option_the_others_leave_nothing_to_do_is_refused_naming_it",
}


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


# --- the other verbs' options reach their stage; the cases that would do nothing are refused ---------
CAMERA = "PINHOLE 64 48 50 50 32 24"


def _update_inputs(tmp_path):
    """A saved map (its keyframes ``images/frame 00k.png``) and a folder of one session image."""
    from helpers import small_map, write_png

    small_map(freak=False).save(tmp_path / "map")
    (tmp_path / "session").mkdir()
    write_png(tmp_path / "session" / "a.png")
    return tmp_path / "map", tmp_path / "session"


def test_map_update_options_reach_the_update(monkeypatch, tmp_path, capsys):
    seen = _capture(monkeypatch, "hierloc.build.update_cli", "update_map")
    base, images = _update_inputs(tmp_path)
    argv = ["map", "update", str(base), "--images", str(images), "--camera", CAMERA, "--out", str(tmp_path / "o")]
    assert hierloc_main([*argv, "--max-rounds", "3", "--stop-after-failures", "4", "--frame-interval", "0.3"]) == 2
    assert (seen["kwargs"]["max_rounds"], seen["kwargs"]["stop_after_failures"]) == (3, 4)
    assert seen["args"][3].stream.frame_interval_s == 0.3 and seen["args"][3].stream.enabled
    # --map-images: the map's own images, by the keyframes' names; a folder with none of them would do nothing
    (tmp_path / "elsewhere").mkdir()
    seen.clear()
    capsys.readouterr()
    assert hierloc_main([*argv, "--map-images", str(tmp_path / "elsewhere")]) == 2 and not seen
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--map-images" in err and "none of the 4 keyframe images" in err and "refused" in err
    (tmp_path / "own" / "images").mkdir(parents=True)
    __import__("shutil").copy(images / "a.png", tmp_path / "own" / "images" / "frame 002.png")
    assert hierloc_main([*argv, "--map-images", str(tmp_path / "own")]) == 2
    assert seen["args"][6] == str(tmp_path / "own")


def test_map_merge_options_reach_the_merge(monkeypatch, tmp_path):
    from helpers import small_map

    seen = _capture(monkeypatch, "hierloc.build.merge", "merge_maps")
    small_map(freak=False).save(tmp_path / "a")
    small_map(seed=1, freak=False).save(tmp_path / "b")
    argv = ["map", "merge", str(tmp_path / "a"), str(tmp_path / "b"), "--images", str(tmp_path), "--out", str(tmp_path / "c")]
    assert hierloc_main([*argv, "--max-error", "0.25", "--similarity", "--min-keyframes", "4", "--min-inliers", "30"]) == 2
    assert seen["args"][4:] == (4, 30, 0.25, True)
    assert hierloc_main(argv) == 2
    assert seen["args"][4:] == (5, 50, None, False)


def test_map_prune_options_reach_the_prune(monkeypatch, tmp_path):
    seen = _capture(monkeypatch, "hierloc.build.prune", "prune_map")
    monkeypatch.setattr(__import__("hierloc.build.update", fromlist=["x"]), "localize_session", lambda *args, **kwargs: [])
    base, images = _update_inputs(tmp_path)
    argv = ["map", "prune", str(base), "--images", str(images), "--camera", CAMERA, "--out", str(tmp_path / "o")]
    assert hierloc_main([*argv, "--min-views", "3", "--redundant", "0.5", "--min-inliers", "20"]) == 2
    assert seen["args"][2:5] == (3, 0.5, 20)


def test_map_view_options_reach_the_view(monkeypatch, tmp_path):
    seen = _capture(monkeypatch, "hierloc.tools.view", "write_map_view")
    argv = ["map", "view", "M", "--out", "v.html", "--poses", "p.jsonl", "--truth", "gt.txt", "--color-by", "height", "--max-points", "9"]
    assert hierloc_main(argv) == 2
    assert seen["args"][2:] == (["p.jsonl"], "gt.txt", 9, "height")


def test_demo_rebuild_reaches_the_demo(monkeypatch, tmp_path):
    seen = _capture(monkeypatch, "hierloc.tools.demo", "run_demo")
    for rebuild in ([], ["--rebuild"]):
        assert hierloc_main(["demo", "--cache", str(tmp_path), *rebuild]) == 2
        assert seen["kwargs"]["rebuild"] is bool(rebuild) and seen["args"][0] == tmp_path / "demo"


def test_freak_with_features_it_cannot_describe_is_refused(monkeypatch, tmp_path, capsys):
    """FREAK describes SIFT keypoints: ``--freak`` with an XFeat profile was dropped by every builder
    (``build.freak and features.kind == "sift"``); refused, before any work, by map build and import-colmap."""
    seen = _capture(monkeypatch, "hierloc.build.builder", "build_map_from_colmap")
    builds = (
        ["map", "build", "--colmap", "M", "--images", "I", "--out", str(tmp_path / "m")],
        ["map", "import-colmap", "S", "--database", "D", "--images", "I", "--out", str(tmp_path / "m"), "--no-retrieval"],
    )
    for argv in builds:
        capsys.readouterr()
        assert hierloc_main([*argv, "--freak", "--profile", "xfeat"]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "--freak does nothing with --profile xfeat" in err and "refused" in err, err
    assert not seen
    assert hierloc_main([*builds[0], "--freak"]) == 2 and seen["args"][2].build.freak


def test_workers_1_with_ray_is_a_local_ray_of_one_cpu(monkeypatch):
    """``--workers 1`` is in this process with the local executor, and the local Ray's one CPU with
    ``--executor ray`` (the executor is not ignored); with ``--ray-address`` it is refused (NEEDS)."""
    from hierloc.build import executors

    started = []

    class FakeRay:
        def __init__(self, workers, address=None, retries=2, progress=True):
            started.append((workers, address))

    monkeypatch.setattr(executors, "RayExecutor", FakeRay)
    assert isinstance(executors.make_executor("ray", 1), FakeRay) and started == [(1, None)]
    assert isinstance(executors.make_executor("local", 1), executors.SerialExecutor)
