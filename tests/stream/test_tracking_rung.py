"""The stream's tracking rung (issue 31): a tracked frame extracts with stream.max_keypoints /
stream.resize_max; a tracked frame that fails relocalizes with the full setting's features."""

import numpy as np
import pytest

from hierloc.config import ProfileError, load_profile
from hierloc.features import make_extractor
from hierloc.localize.localizer import Localizer
from hierloc.stream.tracking import Tracker


class RecordingExtractor:
    """The profile's SIFT, recording what each call asked for (resize_max, max_keypoints)."""

    def __init__(self, profile):
        self.inner = make_extractor(profile.features, profile.retrieval)
        self.asked = []
        self.contrasts = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __call__(self, image, camera=None, resize_max=None, max_keypoints=None, contrast_threshold=None):
        self.asked.append((resize_max, max_keypoints))
        self.contrasts.append(contrast_threshold)
        return self.inner(image, camera, resize_max=resize_max, max_keypoints=max_keypoints, contrast_threshold=contrast_threshold)


@pytest.fixture(scope="module")
def synthetic(build_synthetic_map):
    return build_synthetic_map()


def _localizer(map, **stream):
    # driven here as a stream's tracker drives it: no per-frame keypoint cap (features.rich_*, tests/localize/test_rich_keypoints.py)
    profile = load_profile("default").replace(
        localizer={"prior": "all"}, stream={"retrieval_every": 0, **stream}, features={"rich_inliers": 0}
    )
    extractor = RecordingExtractor(profile)
    return Localizer(map, profile, extractor=extractor), extractor


def test_the_default_profile_tracks_at_480_px_and_xfeat_at_its_graphs_size():
    profile = load_profile("default")
    assert (profile.stream.resize_max, profile.stream.max_keypoints) == (480, 1500)
    assert load_profile("xfeat").stream.resize_max == 0  # XFeat's fixed-size graphs
    with pytest.raises(ProfileError, match="XFeat runs fixed-size graphs"):
        load_profile("xfeat").replace(stream={"resize_max": 480})


def test_the_tracked_frame_extracts_at_the_rung_and_a_relocalization_at_the_full_setting(synthetic):
    map, queries = synthetic
    image, camera, _ = queries[0]
    localizer, extractor = _localizer(map, max_keypoints=300, resize_max=480)
    full = (640, 2000)
    front = localizer.front(image, camera, tracking=True)
    assert extractor.asked == [(480, 300)] and front.reduced and len(front.features) <= 300
    again = localizer.reprior(front)  # a failed tracked frame: the hierarchy needs the full features
    assert extractor.asked[-1] == full and len(again.features) > 300
    localizer.finish(again, localizer.search_places(again))
    extractor.asked.clear()
    localizer.front(image, camera)  # a frame that runs the hierarchy: the full setting
    assert extractor.asked == [full]
    # a rung above the frame's setting is that setting (capped); rung 0 is the profile's: either way a
    # relocalization reuses the features
    localizer, extractor = _localizer(map, max_keypoints=5000, resize_max=800)
    assert localizer.tracking_knobs(localizer.knobs) == localizer.knobs
    # rung 0: as the profile, and a relocalization reuses the features
    localizer, extractor = _localizer(map, max_keypoints=0, resize_max=0)
    front = localizer.front(image, camera, tracking=True)
    localizer.reprior(front)
    assert extractor.asked == [full] and not front.reduced


def test_a_stream_tracks_with_the_rung_and_relocalizes_a_failed_frame_with_full_features(synthetic):
    map, queries = synthetic
    image, camera, truth = queries[0]
    localizer, extractor = _localizer(map, max_keypoints=500, resize_max=0, confirm=1)
    tracker = Tracker(localizer)
    tracker.set_initial_pose(truth, stamp=0.0)
    tracked = tracker.localize(image, camera, stamp=0.1)
    assert tracked.success and tracked.prior_used == "tracking", tracked.reason
    assert extractor.asked == [(640, 500)] and tracked.num_keypoints <= 500
    assert tracked.setting["max_keypoints"] == 500  # the record says what the features ran with
    # an initial pose far from the truth: the guided pass fails, the same frame relocalizes
    extractor.asked.clear()
    wrong = truth.copy()
    wrong[:3, 3] += 50.0
    tracker.set_initial_pose(wrong, stamp=1.0)
    result = tracker.localize(image, camera, stamp=1.1)
    assert extractor.asked == [(640, 500), (640, 2000)]  # the rung's pass, then the full extraction
    assert result.prior_used != "tracking" and result.num_keypoints > 500 and result.setting["max_keypoints"] == 2000


def test_a_tracked_frame_after_a_pose_with_many_inliers_extracts_at_most_rich_max_keypoints(synthetic):
    map, queries = synthetic
    first, camera, _ = queries[0]
    asked = {}
    for rich_inliers in (10, 10**6, 0):
        localizer, extractor = _localizer(
            map, max_keypoints=1500, resize_max=0, confirm=1, rich_inliers=rich_inliers, rich_max_keypoints=400
        )
        tracker = Tracker(localizer)
        relocalized = tracker.localize(first, camera, stamp=0.0)  # the hierarchy: a consistent pose (confirm 1)
        assert relocalized.consistent and relocalized.num_inliers >= 100, relocalized.reason  # stream.min_inliers: tracked next
        tracked = tracker.localize(first, camera, stamp=0.1)  # the camera still
        assert tracked.prior_used == "tracking", tracked.reason
        asked[rich_inliers] = extractor.asked[-1]
    assert asked == {10: (640, 400), 10**6: (640, 1500), 0: (640, 1500)}
    assert load_profile("default").stream.rich_inliers == 500 and load_profile("default").stream.rich_max_keypoints == 1000
    # a pose hint's keyframe points are no inliers: the frame after it extracts at stream.max_keypoints
    localizer, extractor = _localizer(map, max_keypoints=1500, resize_max=0, rich_inliers=10, rich_max_keypoints=400)
    tracker = Tracker(localizer)
    tracker.set_initial_pose(queries[0][2], stamp=0.0)
    assert tracker.localize(first, camera, stamp=0.1).prior_used == "tracking" and extractor.asked == [(640, 1500)]
    # the cap only lowers the stream's own: never above stream.max_keypoints
    localizer, _ = _localizer(map, max_keypoints=300, resize_max=0)
    localizer.tracking_keypoints = 1000
    assert localizer.tracking_knobs(localizer.knobs).max_keypoints == 300
    localizer, _ = _localizer(map, max_keypoints=0, resize_max=0)  # 0: the features' 2,000, then the cap
    localizer.tracking_keypoints = 1000
    assert localizer.tracking_knobs(localizer.knobs).max_keypoints == 1000


def test_calibrate_measures_tracking_rungs_that_write_and_load_and_old_device_files_still_load(synthetic, tmp_path):
    import dataclasses

    from helpers import device

    from hierloc.config import load_device
    from hierloc.tools.calibrate import tracking_rungs, write_device_file

    map, queries = synthetic
    profile = load_profile("default").replace(localizer={"prior": "all"}, stream={"retrieval_every": 0, "resize_max": 0})
    names = [f"{i:06d}.png" for i in range(len(queries))]
    images = {n: q[0] for n, q in zip(names, queries)}
    gt = {n: q[2] for n, q in zip(names, queries)}
    stream = [(n, q[1]) for n, q in zip(names, queries)]
    rungs = tracking_rungs(map, profile, stream, images, gt, 0.05, rungs=((0, 0, 0.0), (300, 480, 16.0)))
    assert [(r.max_keypoints, r.resize_max, r.search_radius_px) for r in rungs] == [(0, 0, 24.0), (300, 480, 16.0)]
    for r in rungs:
        assert r.features_ms >= 0 and 0 <= r.recall <= 1 and 0 <= r.tracked_share <= 1 and r.total_ms > 0
    assert rungs[0].recall > 0  # the synthetic room localizes at the profile's setting
    table = dataclasses.replace(device(), tracking_rungs=rungs)
    path = tmp_path / "board.yaml"
    write_device_file(path, table)  # checks the load-back itself
    assert load_device(path).tracking_rungs == rungs
    # a device file written before the tracking rungs (no tracking_rungs key) still loads
    older = tmp_path / "older.yaml"
    older.write_text(path.read_text().split("tracking_rungs:")[0])
    assert load_device(older).tracking_rungs == [] and load_device(older).settings == table.settings
    assert load_device("x86-2core").tracking_rungs  # the shipped model has them (calibrated on tum_rpy)
    path.write_text(path.read_text().replace("tracked_share: ", "tracked_share: 7", 1))
    with pytest.raises(ProfileError, match=r"tracking_rungs\[0\]\.recall and tracked_share"):
        load_device(path)


def test_the_governor_predicts_tracked_frames_at_the_rung_and_counts_the_reextraction():
    from helpers import Clock, device

    from hierloc.localize.governor import Governor

    stream = {"resize_max": 0}  # the full setting (the default tracks at 480 px)
    base = load_profile("default").replace(governor={"enabled": True, "frame_budget_ms": 1000.0, "deadline": True}, stream=stream)
    full = Governor(base, device=device(), clock=Clock())
    rung = Governor(base.replace(stream={"resize_max": 480, "max_keypoints": 500}), device=device(), clock=Clock())
    full.begin_frame(tracking=True)
    rung.begin_frame(tracking=True)
    # tracked features (the model: 5 + 100 ms/Mpx): the 640 px rung at 480 px (the 480 px rung's
    # pixels), the 480 and 320 px rungs as they are; then their prior-overlap twins, the same
    np.testing.assert_allclose(rung._stage_model[:, 0], [5 + 100 * 0.1728, 5 + 100 * 0.1728, 5 + 100 * 0.0768] * 2)
    assert (rung.predicted_ms() < full.predicted_ms()).all()
    rung.begin_frame(tracking=False)  # a frame that runs the hierarchy: the rungs as calibrated
    np.testing.assert_allclose(rung._stage_model, full._paths[False][0])
    # the relocalization after a rung's tracked pass extracts again: it fits a budget the
    # network alone fits only when the features fit too
    tight = Governor(base.replace(governor={"frame_budget_ms": 20.0}), device=device(), clock=Clock())
    tight.begin_frame(tracking=True)
    assert tight.relocalization_fits(500, 100, 3.0) and not tight.relocalization_fits(500, 100, 3.0, reextract=True)


def test_a_streams_frames_extract_at_the_streams_contrast_and_a_frame_alone_at_the_features(synthetic):
    map, queries = synthetic
    image, camera, truth = queries[0]
    localizer, extractor = _localizer(map, contrast_threshold=0.015)
    localizer.front(image, camera)  # a frame on its own: features.contrast_threshold
    assert extractor.contrasts == [None]
    tracker = Tracker(localizer)  # a stream's frames, tracked and relocalized: stream.contrast_threshold
    tracker.set_initial_pose(truth, stamp=0.0)
    assert tracker.localize(image, camera, stamp=0.1).prior_used == "tracking"
    wrong = truth.copy()
    wrong[:3, 3] += 50.0
    tracker.set_initial_pose(wrong, stamp=1.0)
    assert tracker.localize(image, camera, stamp=1.1).prior_used != "tracking"  # relocalized, extracted again
    assert extractor.contrasts == [None, 0.015, 0.015, 0.015] and len(extractor.asked) == 4
    tracker.close()
    localizer, extractor = _localizer(map, contrast_threshold=0.0)  # 0: the features' in a stream too
    Tracker(localizer).localize(image, camera, stamp=0.0)
    assert extractor.contrasts == [None]


@pytest.mark.parametrize("reduced, governed", [(True, False), (False, False), (True, True)])
def test_a_relocalization_after_a_weak_consistent_frame_extracts_at_the_rung_only_when_asked(synthetic, reduced, governed):
    map, queries = synthetic
    image, camera, _ = queries[0]
    full, rung = (640, 2000), (640, 500)
    localizer, extractor = _localizer(map, max_keypoints=500, resize_max=0, confirm=1, relocalize_at_rung=reduced)
    if governed:  # a budget far above the frame: the governor's top setting, which it learns the cost of
        profile = localizer.profile.replace(governor={"enabled": True, "frame_budget_ms": 60_000.0, "device": "x86-2core"})
        localizer = Localizer(map, profile, extractor=extractor)
    reduced = reduced and not governed
    tracker = Tracker(localizer)
    first = tracker.localize(image, camera, stamp=0.0)  # nothing to track from: the full setting
    assert first.consistent and extractor.asked == [full], first.reason
    tracker.retrieval_next = True  # as a consistent pose under stream.min_inliers leaves it
    second = tracker.localize(image, camera, stamp=0.1)  # consistent but weak before: the hierarchy again
    assert second.prior_used == "all" and second.consistent, second.reason
    assert extractor.asked[-1] == (rung if reduced else full)
    assert second.setting["max_keypoints"] == (500 if reduced else 2000)  # the record says what the features ran with
    failed = tracker.localize(np.zeros_like(image), camera, stamp=0.2)  # no features: a failure
    assert not failed.success
    after = tracker.localize(image, camera, stamp=0.3)  # after a failure: the full setting, flag or not
    assert after.prior_used == "all" and extractor.asked[-1] == full
    assert load_profile("default").stream.relocalize_at_rung is True


@pytest.mark.parametrize("at_rung", [True, False])
def test_a_chains_next_relocalization_extracts_at_the_rung(synthetic, at_rung):
    map, queries = synthetic
    image, camera, _ = queries[0]
    localizer, extractor = _localizer(map, max_keypoints=500, resize_max=0, confirm=3, relocalize_at_rung=at_rung)
    tracker = Tracker(localizer)
    first = tracker.localize(image, camera, stamp=0.0)  # a chain of one: unconfirmed, nothing to track from
    assert first.success and not first.consistent and extractor.asked == [(640, 2000)], first.reason
    second = tracker.localize(image, camera, stamp=0.1)  # the chain's next pose: near the first
    assert second.prior_used == "all" and extractor.asked[-1] == ((640, 500) if at_rung else (640, 2000))


def test_rungs_under_the_streams_size_are_calibrated_with_the_budgets_inlier_bar(synthetic, monkeypatch):
    """A governor runs a rung smaller than the stream's own only where that one does not fit, and there a guided
    pose of ``stream.budget_min_inliers`` stands: the calibration's stream of that rung keeps the same bar (at the
    stream's own, kitti07's 240 px frames never tracked and the rung was written with 0 ms stages)."""
    from hierloc.stream import tracking
    from hierloc.tools.calibrate import tracking_rungs

    bars = {}

    class Recording(tracking.Tracker):
        def __init__(self, localizer, *args, **kwargs):
            stream = localizer.profile.stream
            bars[(stream.max_keypoints, stream.resize_max)] = stream.min_inliers
            super().__init__(localizer, *args, **kwargs)

    monkeypatch.setattr(tracking, "Tracker", Recording)
    map, queries = synthetic
    names = [f"{i:06d}.png" for i in range(3)]
    images = {n: q[0] for n, q in zip(names, queries)}
    stream = [(n, q[1]) for n, q in zip(names, queries)]
    rungs = ((0, 0, 0.0), (0, 480, 0.0), (300, 320, 12.0))
    profile = load_profile("default").replace(localizer={"prior": "all"}, stream={"retrieval_every": 0, "resize_max": 480})
    measured = tracking_rungs(map, profile, stream, images, None, 0.05, rungs=rungs)
    assert len(measured) == 3
    assert bars == {(0, 0): 100, (0, 480): 100, (300, 320): 50}  # the stream's 480 px and the full size keep 100
    bars.clear()
    off = profile.replace(stream={"budget_min_inliers": 0})  # the rule off: every rung at the stream's bar
    tracking_rungs(map, off, stream, images, None, 0.05, rungs=rungs)
    assert set(bars.values()) == {100}
