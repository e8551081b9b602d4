"""Issue 31 item 3, the network off a stream's critical path: under a budget the network does not fit,
a relocalization uses prior frames that need no network now (the latest background check's, the
keyframes around the last pose) and starts the network in the background; its pose is judged as any
relocalization's. A scripted localizer and a gated network (no timing); the governor's side with a
fake clock."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
from helpers import Clock, Counting, device
from test_tracking import CAMERA, GatedSource, ScriptedLocalizer, _config, _pose, _smooth

from hierloc.config import load_profile
from hierloc.localize.governor import Governor
from hierloc.stream.tracking import Tracker


class OffpathLocalizer(ScriptedLocalizer):
    """A scripted localizer whose budget fits no network (``network_fits``: the governor's say, and a
    failed tracked frame's ``relocalization_fits``) but a relocalization without it.
    ``synchronous``: the frames whose front or reprior ran the network on the frame itself."""

    def __init__(self, poses, answer, **kwargs):
        super().__init__(poses, **kwargs)
        self.governor = SimpleNamespace(network_fits=lambda: False, allow_overlap=True)
        self.prior_source = GatedSource(answer)
        self.synchronous = []

    def _front(self, frame, prior_frames, network: bool):
        if network:
            self.synchronous.append(frame)
        front = super()._front(frame, prior_frames, network)
        front.budget = SimpleNamespace(relocalization_fits=lambda points, keypoints, reextract=False, network=True: not network)
        return front


def _tracker(localizer, **config):
    values = {"confirm": 1, "retrieval_every": 0, "covisible_frames": 1, "nearest_frames": 1, "background_widen": 1, **config}
    return Tracker(localizer, _config(**values))


def _settle(tracker):
    """Let a started check finish (a real frame takes longer than the worker needs to be scheduled)."""
    if tracker.check.pending:
        tracker.check._job[0].result(10.0)


def _started(source, count: int) -> list:
    """The frames the gated network was given, once ``count`` jobs reached it (a worker thread starts them)."""
    deadline = time.monotonic() + 10.0
    while len(source.seen) < count and time.monotonic() < deadline:
        time.sleep(0.001)
    return source.seen


def test_a_failed_tracked_frame_without_budget_for_the_network_relocalizes_from_the_background_prior():
    # frame 4's relocalized pose has 50 inliers (< stream.min_inliers): the network checks it in the background
    localizer = OffpathLocalizer(_smooth(7), answer=[1, 2], tracked_fails={4}, inliers={4: 50})  # the check agrees (keyframe 1)
    localizer.prior_source.gate.set()
    tracker = _tracker(localizer)
    results = [tracker.localize(i, CAMERA, stamp=0.1 * i) for i in range(7)]
    # frame 0 has nothing to relocalize from (no pose, no check): the network on the frame, once
    assert localizer.synchronous == [0] and results[0].prior_used == "retrieval"
    failed = results[4]
    assert (4, "tracking") in localizer.calls and (4, "retrieval") in localizer.calls  # the same frame, relocalized
    assert failed.success and failed.prior_used == "background" and failed.timings["network"] == 0.0
    assert localizer.extracted.count(4) == 1 and tracker.offpath_frames == 1
    # its prior: the keyframes around the last consistent pose (x = 0.3 m: keyframes 0 and 1), not the network's
    assert set(failed.prior_frames.tolist()) <= {0, 1} and len(failed.prior_frames)
    _settle(tracker)
    assert localizer.prior_source.seen == [4]  # ... which started in the background on frame 4's own image
    # consistent, and tracked from next (not relocalized again at the setting that gave it few inliers)
    assert failed.consistent is True and [r.prior_used for r in results[5:]] == ["tracking", "tracking"]
    assert tracker.last_check.frame == 4 and tracker.last_check.agrees
    tracker.close()
    # with as many inliers as a tracked pose needs, a consistent relocalization starts no network at all
    # (it would only take a core from the next tracked frames)
    localizer = OffpathLocalizer(_smooth(7), answer=[1, 2], tracked_fails={4})
    localizer.prior_source.gate.set()
    tracker = _tracker(localizer)
    results = [tracker.localize(i, CAMERA, stamp=0.1 * i) for i in range(7)]
    assert results[4].prior_used == "background" and results[4].consistent and not tracker.check.pending
    assert localizer.prior_source.seen == [] and localizer.synchronous == [0]
    tracker.close()


def test_a_late_background_result_is_used_for_the_next_frame_and_never_for_a_wrong_one():
    # tracked frames 3-6 fail: each relocalizes without the network; the check of frame 3 answers keyframe 5
    # (with few inliers each: consistent poses the network checks in the background)
    localizer = OffpathLocalizer(_smooth(12), answer=[5], tracked_fails={3, 4, 5, 6}, inliers=dict.fromkeys(range(3, 7), 50))
    tracker = _tracker(localizer)
    results = [tracker.localize(i, CAMERA, stamp=0.1 * i) for i in range(4)]
    assert results[3].prior_used == "background" and tracker.check.pending and _started(localizer.prior_source, 1) == [3]
    results.append(tracker.localize(4, CAMERA, stamp=0.4))  # the check is not done: frame 4 does not wait for it
    assert results[4].prior_used == "background" and 5 not in results[4].prior_frames and tracker.check.pending
    localizer.prior_source.gate.set()
    _settle(tracker)  # the verdict arrives during frame 4 ...
    results.append(tracker.localize(5, CAMERA, stamp=0.5))
    assert results[5].prior_frames[0] == 5  # ... and is frame 5's prior, first
    assert tracker.last_check.frame == 3 and localizer.synchronous == [0]
    # a check started before a reset (here an initial pose: another generation) is never a prior after it
    _settle(tracker)
    assert localizer.prior_source.seen == [3, 5]  # frame 5 started the next check (the gate is open)
    tracker.set_initial_pose(_pose(0.6), stamp=0.55)
    after = tracker.localize(6, CAMERA, stamp=0.6)  # its tracked pass fails: relocalized without the network
    assert after.prior_used == "background" and 5 not in after.prior_frames
    assert tracker.last_check.frame == 3 and tracker.last_check.generation != tracker.generation  # frame 5's: dropped
    # nor is a check older than stream.background_prior_frames frames
    localizer = OffpathLocalizer(_smooth(12), answer=[5], tracked_fails={3, 6}, inliers={3: 50, 6: 50})
    localizer.prior_source.gate.set()
    tracker = _tracker(localizer, background_prior_frames=1)
    results = [tracker.localize(i, CAMERA, stamp=0.1 * i) for i in range(4)]
    _settle(tracker)
    results += [tracker.localize(i, CAMERA, stamp=0.1 * i) for i in range(4, 7)]  # frame 6 is 3 frames after the check
    assert results[6].prior_used == "background" and 5 not in results[6].prior_frames
    tracker.close()


def test_a_stale_prior_pose_is_not_published_consistent_before_confirmation():
    # the camera is kidnapped after frame 4 (30 m on): the tracked passes fail, the motion model is
    # dropped, and the relocalizations run from the last check's frames and the chain's keyframes, never the network
    poses = _smooth(5) + [None] * 3 + [_pose(30.0 + 0.1 * i) for i in range(6)]
    localizer = OffpathLocalizer(poses, answer=[5])
    localizer.prior_source.gate.set()
    tracker = _tracker(localizer, confirm=3, max_inconsistent=3)
    results = []
    for i in range(len(poses)):
        results.append(tracker.localize(i, CAMERA, stamp=0.1 * i))
        _settle(tracker)
    # the start: the network once (nothing else to look with), then the chain's relocalizations from
    # the keyframes around its last pose; published consistent only once three agree
    assert localizer.synchronous == [0]
    assert [r.prior_used for r in results[:3]] == ["retrieval", "background", "background"]
    assert [r.consistent for r in results[:3]] == [False, False, True]
    assert results[7].tracking_state == "lost"
    jump = results[8:]
    assert all(r.prior_used == "background" for r in jump[:3]) and jump[0].prior_frames[0] == 5  # the check's frames
    assert [r.consistent for r in jump] == [False, False, True, True, True, True]
    assert [r.tracking_state for r in jump[:2]] == ["relocalizing", "relocalizing"]
    tracker.close()


def test_the_governor_plans_a_given_prior_without_the_network_and_keeps_its_own_place():
    profile = load_profile("default").replace(governor={"enabled": True, "frame_budget_ms": 50.0, "min_frames": 1})
    slow = device()
    slow.network_ms = 200.0  # slower than the budget: no setting that waits for it fits
    governor = Governor(profile, device=slow, clock=Clock(), with_network=True)
    governor.allow_overlap = False
    assert not governor.network_fits()
    cheapest = governor.begin_frame()  # the network on the frame: nothing fits, the cheapest setting
    assert cheapest.resize_max == 320
    given = governor.begin_frame(given_prior=True)  # no network: the 480 px setting fits (5 + 17 + 8 + 2 ms)
    assert given.resize_max == 480 and governor.index == 1
    assert governor.begin_frame().resize_max == 320  # the frames with the network keep their own place
    assert governor.begin_frame(given_prior=True).resize_max == 480
    # a failed tracked frame relocalizing without the network: what the time left affords
    governor.begin_frame(tracking=True)
    assert governor.given_prior_setting().resize_max == 480
    assert not governor.relocalization_fits(1000, 3000, 9.0) and governor.relocalization_fits(1000, 3000, 9.0, network=False)
    fast = device()
    assert Governor(profile, device=fast, clock=Clock()).network_fits()
    assert np.isfinite(governor.predicted_ms()).all()


def test_a_relocalized_tracked_frame_reuses_its_features_when_the_rung_is_the_settings_size(build_synthetic_map):
    """A rung at the setting's working size with more keypoints (here 320 px, the profile's 2,000
    against the setting's 1,000): the relocalization reuses the frame's features (one extraction) and
    its record says what they ran with; another size extracts again (tests/localize/test_governor_rungs.py)."""
    import dataclasses

    from hierloc.config import TrackingRung
    from hierloc.features import make_extractor
    from hierloc.localize.localizer import Localizer

    map, queries = build_synthetic_map()
    image, camera, _ = queries[0]
    rung = TrackingRung(0, 320, 24.0, features_ms=9.0, matching_ms=2.0, pnp_ms=2.0, total_ms=15.0, recall=1.0, tracked_share=0.9)
    table = dataclasses.replace(device(), tracking_rungs=[rung])
    profile = load_profile("default").replace(
        localizer={"prior": "all"}, governor={"enabled": True, "frame_budget_ms": 28.0}, stream={"retrieval_every": 0}
    )
    localizer = Localizer(map, dataclasses.replace(profile, device=table), extractor=Counting(make_extractor(profile.features)))
    for _ in range(3):  # frames with the network push the setting down to 320 px / 1,000 keypoints (the budget)
        localizer.budget()
    assert (localizer.governor.setting.resize_max, localizer.governor.setting.max_keypoints) == (320, 1000)
    front = localizer.front(image, camera, tracking=True)
    tracked = {"resize_max": 320, "max_keypoints": 2000, "contrast_threshold": None}  # no tracker: the features' contrast
    assert localizer.extractor.calls == [tracked] and front.budget.knobs.max_keypoints == 1000
    again = localizer.reprior(front)
    assert len(localizer.extractor.calls) == 1 and again.features is front.features
    result = localizer.finish(again, localizer.search_places(again))
    assert result.setting["resize_max"] == 320 and result.setting["max_keypoints"] == 2000
    localizer.close()
