import pytest

from hierloc.config import Profile, ProfileError, load_profile


def test_default_profile_has_paper_settings():
    profile = load_profile("default")
    assert isinstance(profile, Profile)
    assert profile.retrieval.num_prior_frames == 10
    assert profile.matching.epsilon == 3.0
    assert profile.pose.min_inliers == 12
    assert profile.localizer.stop_at_first_valid is True


def test_shipped_profiles_load_and_inherit():
    fast = load_profile("fast")
    assert fast.retrieval.num_prior_frames == 5 and fast.matching.epsilon == 9.0
    assert fast.pose.min_inliers == load_profile("default").pose.min_inliers
    jetson = load_profile("jetson-tx2")
    assert jetson.governor.enabled and jetson.retrieval.providers[0] == "tensorrt"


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
