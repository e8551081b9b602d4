"""features.rich_inliers / rich_max_keypoints (issue 31): a frame on its own extracts fewer keypoints after one
whose pose had plenty of inliers; a failure lifts the cap; a forced setting, a governor and a stream's tracker
run their own keypoints."""

import dataclasses

import numpy as np
import pytest
from helpers import device

from hierloc.config import ProfileError, load_profile
from hierloc.features import make_extractor
from hierloc.localize.localizer import Localizer
from hierloc.stream.tracking import Tracker


class RecordingExtractor:
    """The profile's SIFT, recording the keypoint budget of each call."""

    def __init__(self, profile):
        self.inner = make_extractor(profile.features, profile.retrieval)
        self.asked = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __call__(self, image, camera=None, resize_max=None, max_keypoints=None, contrast_threshold=None):
        self.asked.append(max_keypoints)
        return self.inner(image, camera, resize_max=resize_max, max_keypoints=max_keypoints, contrast_threshold=contrast_threshold)


@pytest.fixture(scope="module")
def synthetic(build_synthetic_map):
    return build_synthetic_map()


def _localizer(map, governor=False, **features):
    profile = load_profile("default").replace(
        localizer={"prior": "all"}, features=features, governor={"enabled": governor}, stream={"retrieval_every": 0}
    )
    if governor:  # a made-up device model, a budget every rung fits
        profile = profile.replace(governor={"frame_budget_ms": 10_000.0}, device=dataclasses.asdict(device()))
    extractor = RecordingExtractor(profile)
    return Localizer(map, profile, extractor=extractor), extractor


def test_defaults_and_validation():
    features = load_profile("default").features
    assert (features.rich_inliers, features.rich_max_keypoints) == (500, 1500)
    with pytest.raises(ProfileError, match="rich_inliers"):
        load_profile("default").replace(features={"rich_inliers": -1})


def test_a_frame_after_a_rich_pose_extracts_at_most_rich_max_keypoints_and_a_failure_lifts_the_cap(synthetic):
    map, queries = synthetic
    image, camera, _ = queries[0]
    localizer, extractor = _localizer(map, rich_inliers=10, rich_max_keypoints=300)
    first = localizer.localize(image, camera)
    assert first.success and first.num_inliers >= 10, first.reason
    assert localizer.rich_keypoints == 300 and first.setting["max_keypoints"] == 2000
    second = localizer.localize(image, camera)
    assert extractor.asked == [2000, 300]
    # the record says what the features ran with, and the frame kept the strongest 300
    assert second.setting["max_keypoints"] == 300 and 0 < second.num_keypoints <= 300
    assert second.success, second.reason
    blank = np.full_like(image, 128)  # no keypoints: no pose, and the next frame is uncapped again
    failed = localizer.localize(blank, camera)
    assert not failed.success and localizer.rich_keypoints is None
    localizer.localize(image, camera)
    assert extractor.asked == [2000, 300, 300, 2000]


def test_a_pose_under_rich_inliers_or_the_rule_off_never_caps(synthetic):
    map, queries = synthetic
    image, camera, _ = queries[0]
    for features in ({"rich_inliers": 10**6}, {"rich_inliers": 0}, {"rich_inliers": 10, "rich_max_keypoints": 0}):
        localizer, extractor = _localizer(map, **features)
        for _ in range(2):
            assert localizer.localize(image, camera).success
        assert extractor.asked == [2000, 2000] and localizer.rich_keypoints is None, features
    # a cap at or above the setting's budget changes nothing
    localizer, extractor = _localizer(map, rich_inliers=10, rich_max_keypoints=5000)
    localizer.localize(image, camera)
    localizer.localize(image, camera)
    assert extractor.asked == [2000, 2000]


def test_a_forced_setting_a_governor_and_a_streams_tracker_run_their_own_keypoints(synthetic):
    map, queries = synthetic
    image, camera, truth = queries[0]
    localizer, extractor = _localizer(map, rich_inliers=10, rich_max_keypoints=300)
    assert localizer.localize(image, camera).success
    localizer.localize(image, camera, setting=localizer.knobs)  # a forced setting runs as given
    assert extractor.asked == [2000, 2000]
    localizer, extractor = _localizer(map, governor=True, rich_inliers=10, rich_max_keypoints=300)
    for _ in range(2):
        localizer.localize(image, camera)
    assert 300 not in extractor.asked  # the governor's rungs choose the keypoints
    # a stream: the tracker's rules (stream.rich_*), not the per-frame cap
    localizer, extractor = _localizer(map, rich_inliers=10, rich_max_keypoints=300)
    tracker = Tracker(localizer)
    assert not localizer.frames_on_their_own
    wrong = truth.copy()
    wrong[:3, 3] += 50.0
    for stamp in (0.0, 1.0):  # a far initial pose: each frame relocalizes with the full setting
        tracker.set_initial_pose(wrong, stamp=stamp)
        result = tracker.localize(image, camera, stamp=stamp + 0.1)
        assert result.prior_used != "tracking" and result.num_inliers >= 10
    assert 300 not in extractor.asked and localizer.rich_keypoints is None
