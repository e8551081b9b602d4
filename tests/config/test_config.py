import time

import numpy as np
import pytest
from helpers import CAMERA

from hierloc.cli.main import main as hierloc_main
from hierloc.config import MAX_MESSAGE_CHARS, Profile, ProfileError, load_device, load_profile


def test_default_profile_is_the_dataclass_defaults_with_the_papers_n_and_epsilon():
    """Profile() is profiles/default.yaml (a YAML without base: gets what `default` runs), and
    both keep the paper's N and ε."""
    profile = load_profile("default")
    assert isinstance(profile, Profile) and profile == Profile()
    assert profile.retrieval.num_prior_frames == 10
    assert profile.matching.epsilon == 3.0
    assert profile.pose.min_inliers == 12
    assert profile.localizer.place_loop == "pooled" and profile.pose.solver == "usac"


def test_shipped_profiles_load_and_inherit():
    fast = load_profile("fast")
    assert fast.retrieval.num_prior_frames == 5 and fast.matching.epsilon == 9.0
    assert fast.pose.min_inliers == load_profile("default").pose.min_inliers
    jetson = load_profile("paper-tx2-reference")
    # the paper's TX2 table is a reference, not a device model: no governor until calibrated
    assert not jetson.governor.enabled and jetson.device is None and jetson.retrieval.providers[0] == "tensorrt"
    x86 = load_profile("x86-2core")
    assert x86.device is None and x86.governor.device == "x86-2core" and x86.matching == load_profile("default").matching
    assert load_device(x86.governor.device).name == "x86-2core"  # the device table: a file of its own


def test_unknown_key_names_file_and_key(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("matching:\n  epsilom: 3\n")
    with pytest.raises(ProfileError, match=r"p\.yaml.*epsilom"):
        load_profile(path)


def test_wrong_type_and_range_refused(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("retrieval:\n  num_prior_frames: ten\n")
    with pytest.raises(ProfileError, match="num_prior_frames: expected an integer"):
        load_profile(path)
    path.write_text("pose:\n  confidence: 1.0\n")
    with pytest.raises(ProfileError, match="confidence"):
        load_profile(path)


def test_invalid_yaml_and_missing_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("matching: [unclosed\n")
    with pytest.raises(ProfileError, match="not valid YAML"):
        load_profile(path)
    with pytest.raises(ProfileError, match="not found"):
        load_profile(tmp_path / "absent.yaml")
    with pytest.raises(ProfileError, match="no shipped profile"):
        load_profile("no-such-profile")


def test_empty_file_gives_defaults_and_replace_overrides(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    profile = load_profile(path)
    assert profile == Profile()
    changed = profile.replace(matching={"epsilon": 0.5})
    assert changed.matching.epsilon == 0.5 and profile.matching.epsilon == 3.0


def test_paper_profile_is_the_pipeline_before_issue_8():
    from hierloc.config import FeaturesConfig, LocalizerConfig, MatchingConfig, PoseConfig

    paper = load_profile("paper")
    pose = PoseConfig(solver="p3p", reprojection_error_px=4.0, refine_anneal_px=0.0, max_time_ms=0.0, round_iterations=250)
    assert paper.pose == pose
    assert paper.matching == MatchingConfig(rule="ratio", exact_points_per_check=100, index_words=0)  # no vocabulary (issue 31)
    assert paper.localizer == LocalizerConfig(place_loop="first", places="paper")
    assert paper.features.root_sift is False and FeaturesConfig().root_sift is True
    default = load_profile("default")
    assert (default.features.root_sift, default.matching.rule, default.pose.solver, default.localizer.place_loop) == (
        True,
        "mutual",
        "usac",
        "pooled",
    )


def test_issue_8_options_are_validated():
    from hierloc.config import ProfileError

    profile = load_profile("default")
    for section, key, value, message in [
        ("matching", "descriptors", "kmedoids", "descriptors"),
        ("matching", "rule", "both", "rule"),
        ("pose", "solver", "lmeds", "solver"),
        ("pose", "round_iterations", 0, "round_iterations"),
        ("pose", "max_time_ms", -1.0, "max_time_ms"),
        ("pose", "refine_anneal_px", -1.0, "refine_anneal_px"),
        ("localizer", "place_loop", "all", "place_loop"),
        ("localizer", "accept_min_inlier_ratio", 1.5, "accept_min_inlier_ratio"),
        ("localizer", "accept_min_inliers", 3, "accept_min_inliers"),
        ("pose", "confidence", 1.0, r"confidence must be in \(0.0, 1.0\)"),  # open bounds (OpenCV asserts them)
        ("retrieval", "providers", ["tpu"], "providers.0.: must be one of tensorrt, cuda, cpu"),
        ("features", "kind", "orb", "must be one of sift, xfeat"),
    ]:
        with pytest.raises(ProfileError, match=message):
            profile.replace(**{section: {key: value}})
    # the deprecated boolean alias is gone: refused as any unknown key
    with pytest.raises(ProfileError, match="stop_at_first_valid"):
        profile.replace(localizer={"stop_at_first_valid": False})


def test_choices_and_rules_are_checked_for_sections_made_in_code():
    """A section built in code (not coerced from YAML) is checked at validation too: Literal
    choices, open ranges, and the named rules between sections (each written once)."""
    import dataclasses

    from hierloc.config import PROFILE_RULES, MatchingConfig

    profile = load_profile("default")
    wrong = dataclasses.replace(profile, matching=MatchingConfig(rule="both"))
    with pytest.raises(ProfileError, match="rule must be one of ratio, mutual"):
        wrong.validate()
    assert {rule.name for rule in PROFILE_RULES} >= {"descriptor scales are XFeat's", "the direct rung matches medoids"}
    with pytest.raises(ProfileError, match="descriptor_scales applies to features.kind xfeat only"):
        profile.replace(build={"descriptor_scales": [0.5]})


# --- device cost models: files of their own (profiles/devices/*.yaml) ---------------------------
def test_a_profile_with_a_device_section_is_refused_with_the_way_out(tmp_path):
    path = tmp_path / "board.yaml"
    path.write_text("base: default\ndevice:\n  name: board\n  network_ms: 10\n")
    with pytest.raises(ProfileError, match=r"board\.yaml: device: a device cost model is a file of its own.*governor\.device"):
        load_profile(path)


def test_load_device_refuses_a_profile_an_unknown_name_and_bad_values(tmp_path):
    with pytest.raises(ProfileError, match=r"device 'nope': name a shipped device \(x86-2core\) or a \.yaml file"):
        load_device("nope")
    profile = tmp_path / "p.yaml"
    profile.write_text("base: default\nfeatures:\n  max_keypoints: 1000\n")
    with pytest.raises(ProfileError, match=r"p\.yaml: a profile \(sections base, features\), not a device cost model"):
        load_device(profile)
    bad = tmp_path / "d.yaml"
    bad.write_text("name: d\nnetwork_ms: -1\n")
    with pytest.raises(ProfileError, match=r"d\.yaml: stage costs must be >= 0"):
        load_device(bad)
    bad.write_text("name: d\nnetwork_msec: 1\n")
    with pytest.raises(ProfileError, match=r"d\.yaml: top level: unknown key"):
        load_device(bad)


def test_a_budget_without_a_device_is_refused_not_planned_with_another_machines_costs():
    from hierloc.localize.governor import budget_profile

    with pytest.raises(ProfileError, match=r"profile 'default': a frame budget needs this device's cost model.*hierloc calibrate"):
        budget_profile(load_profile("default"), 40.0)
    planned = budget_profile(load_profile("default"), 40.0, "x86-2core")
    assert planned.governor.enabled and planned.governor.device == "x86-2core" and planned.governor.frame_budget_ms == 40.0
    with pytest.raises(ProfileError, match="name a shipped device"):
        budget_profile(load_profile("default"), 40.0, "elsewhere")


# --- profiles: ranges, finite, base, cycles, aliases, foreign contents, message size ---------
def _profile(tmp_path, text: str, name: str = "p.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "text, key",
    [
        ("features:\n  max_keypoints: 1000000000000\n", "features.max_keypoints must be in"),
        ("profiler:\n  window: 10000000000000\n", "profiler.window must be in"),
        ("pose:\n  reprojection_error_px: .inf\n", "pose.reprojection_error_px: expected a finite number"),
        ("pose:\n  iterations: 100000000000000000000\n", "pose.iterations must be in"),
        ("matching:\n  epsilon: 1.0e+20\n", "matching.epsilon must be in"),
        ("matching:\n  max_place_points: -1\n", "matching.max_place_points must be in"),
        ("features:\n  resize_max: -5\n", "features.resize_max must be in"),
        ("governor:\n  frame_budget_ms: .nan\n", "governor.frame_budget_ms: expected a finite number"),
        ("features:\n  max_image_pixels: 0\n", "features.max_image_pixels must be in"),
    ],
)
def test_profile_numbers_out_of_range_refused(tmp_path, text, key):
    path = _profile(tmp_path, text)
    with pytest.raises(ProfileError, match=rf"p\.yaml: {key}"):
        load_profile(path)


def test_every_numeric_profile_field_has_a_range():
    import dataclasses

    for section in dataclasses.fields(Profile):
        cls = section.default_factory if section.default_factory is not dataclasses.MISSING else None
        if cls is None or not dataclasses.is_dataclass(cls):
            continue
        for f in dataclasses.fields(cls):
            value = getattr(cls(), f.name)
            numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
            if numeric or "int" in str(f.type) or "float" in str(f.type):
                assert "range" in f.metadata, f"{section.name}.{f.name} has no range"
                low, high = f.metadata["range"]
                assert np.isfinite(low) and np.isfinite(high)


def test_profile_base_cycles_refused(tmp_path, capsys):
    own = _profile(tmp_path, "base: p.yaml\n")
    with pytest.raises(ProfileError, match=r"p\.yaml: base profiles form a cycle"):
        load_profile(own)
    _profile(tmp_path, "base: b.yaml\nmatching:\n  epsilon: 1.0\n", "a.yaml")
    _profile(tmp_path, "base: a.yaml\n", "b.yaml")
    with pytest.raises(ProfileError, match=r"form a cycle \(.*a\.yaml -> .*b\.yaml -> .*a\.yaml\)"):
        load_profile(tmp_path / "a.yaml")
    code = hierloc_main(
        ["replay", "--map", "m", "--images", str(tmp_path), "--camera", CAMERA, "--profile", str(own), "--out", str(tmp_path / "o.jsonl")]
    )
    assert code == 2 and "cycle" in capsys.readouterr().err
    chained = _profile(tmp_path, "base: fast\nmatching:\n  ratio: 0.7\n", "c.yaml")
    profile = load_profile(chained)  # a shipped base still works, and inherits
    assert profile.matching.ratio == 0.7 and profile.matching.epsilon == 9.0


def test_profile_base_must_be_shipped_or_yaml_and_never_dumps_it(tmp_path):
    secret = tmp_path / "shadow"
    secret.write_text("root:$6$SECRETHASH:19000:0:99999:7:::\nSECRETUSER: 1\n")
    path = _profile(tmp_path, f"base: {secret}\n")
    with pytest.raises(ProfileError, match="name a shipped profile") as caught:
        load_profile(path)
    assert "SECRET" not in str(caught.value)
    with pytest.raises(ProfileError, match="name a shipped profile"):
        load_profile(str(secret))  # --profile itself: a shipped name or a .yaml file
    foreign = tmp_path / "foreign.yaml"
    foreign.write_text("password: " + "SECRETVALUE" * 100 + "\n")
    with pytest.raises(ProfileError, match=r"unknown key\(s\) 'password'") as caught:
        load_profile(_profile(tmp_path, "base: foreign.yaml\n", "q.yaml"))
    assert "SECRETVALUE" not in str(caught.value)
    foreign.write_text("features:\n  max_keypoints: " + "SECRETVALUE" * 1000 + "\n")
    with pytest.raises(ProfileError, match="max_keypoints: expected an integer, got a string of 11000 characters") as caught:
        load_profile(foreign)
    assert "SECRETVALUE" not in str(caught.value) and len(str(caught.value)) < 300


def test_yaml_alias_bomb_refused_fast_with_a_short_message(tmp_path):
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, 9):
        lines.append(f"{chr(97 + i)}: &{chr(97 + i)} [{','.join(['*' + chr(96 + i)] * 9)}]")
    path = _profile(tmp_path, "\n".join(lines) + "\n")
    started = time.perf_counter()
    with pytest.raises(ProfileError, match=r"p\.yaml: not valid YAML \(line 1: YAML anchors and aliases") as caught:
        load_profile(path)
    assert time.perf_counter() - started < 5.0  # expanded, this would take tens of seconds
    assert len(str(caught.value)) <= MAX_MESSAGE_CHARS
    huge = _profile(tmp_path, "matching:\n  " + "\n  ".join(f"k{i}: {i}" for i in range(2000)) + "\n", "huge.yaml")
    with pytest.raises(ProfileError) as caught:
        load_profile(huge)
    assert len(str(caught.value)) <= MAX_MESSAGE_CHARS and "and 1995 more" in str(caught.value)
