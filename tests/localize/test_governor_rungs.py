"""The governor's tracking rungs (issue 31 item 5): a tracked frame's keypoints, working size and
guided window chosen per frame among the rungs ``hierloc calibrate`` measured, to keep the tracked
frame inside the budget; and the worst frame bounded (one full place search after a failed
guided pass unless the budget predicts more fits). Decisions on a fake clock, never timed."""

import dataclasses

import numpy as np
import pytest
from helpers import Clock, Counting, device

from hierloc.config import TrackingRung, load_profile
from hierloc.localize.governor import GovernedBudget, Governor


def rungs():
    """Four calibrated rungs (features / matching / PnP p50s, ms), most accurate first."""
    return [
        TrackingRung(0, 0, 24.0, features_ms=40.0, matching_ms=5.0, pnp_ms=3.0, total_ms=50.0, recall=1.0, tracked_share=0.9),
        TrackingRung(0, 480, 24.0, features_ms=22.0, matching_ms=5.0, pnp_ms=3.0, total_ms=32.0, recall=0.98, tracked_share=0.9),
        TrackingRung(0, 400, 24.0, features_ms=15.0, matching_ms=5.0, pnp_ms=3.0, total_ms=25.0, recall=0.95, tracked_share=0.9),
        TrackingRung(500, 320, 16.0, features_ms=9.0, matching_ms=2.0, pnp_ms=2.0, total_ms=15.0, recall=0.9, tracked_share=0.8),
    ]


def governor(budget_ms, network_ms=10.0, with_rungs=True, **governor_config):
    table = dataclasses.replace(device(), network_ms=network_ms, tracking_rungs=rungs() if with_rungs else [])
    profile = load_profile("default").replace(governor={"enabled": True, "frame_budget_ms": float(budget_ms), **governor_config})
    clock = Clock()
    return Governor(dataclasses.replace(profile, device=table), clock=clock), clock


def tracked_frame(g, clock, load=1.0):
    """One tracked frame that costs its rung's calibrated stages times ``load`` (the fake clock
    advances by it); the rung it ran."""
    g.begin_frame(tracking=True)
    rung = g.tracking_rung
    stages = {"features": rung.features_ms * load, "clustering": 0.5 * load, "matching": rung.matching_ms * load, "pnp": rung.pnp_ms * load}
    total = sum(stages.values())
    clock.now += total / 1e3
    g.observe({**stages, "total": total})
    return rung


def sizes(g, clock, frames, load=1.0):
    return [tracked_frame(g, clock, load).resize_max for _ in range(frames)]


def test_the_tracked_frame_rung_drops_when_the_budget_shrinks_and_climbs_back_only_with_margin():
    g, clock = governor(100.0)
    assert [r.resize_max for r in g.ladder.rungs] == [0, 480, 400, 320]  # most accurate first
    setting = g.index
    # it starts at the profile's own rung (stream.resize_max 480) and climbs to the full size only
    # after governor.min_frames frames there (48.5 ms predicted, under 80 % of 100 ms)
    run = sizes(g, clock, 10)
    assert run[:8] == [480] * 8 and run[-1] == 0
    assert g.index == setting  # tracked frames hold the setting: the rung is what moves
    g.budget_ms = 40.0  # 90 % of it: 36 ms; the full rung's 48.5 does not fit, 480 px's 30.5 does
    assert sizes(g, clock, 1) == [480]
    g.budget_ms = 25.0  # 22.5 ms: 400 px's 23.5 does not fit either, the 320 px rung (13.5) does
    assert sizes(g, clock, 1) == [320]
    # room again (400 px's 23.5 ms is under 80 % of 30 ms), but only min_frames frames after the
    # drop (the drop's own frame counts)
    g.budget_ms = 30.0
    run = sizes(g, clock, 8)
    assert run[:7] == [320] * 7 and run[7] == 400
    # 480 px (30.5 ms) fits 90 % of 36 ms (32.4) but not 80 % of it (28.8): no climb at that margin
    g.budget_ms = 36.0
    assert set(sizes(g, clock, 12)) == {400}
    g.budget_ms = 40.0  # 30.5 <= 32: climbs
    assert sizes(g, clock, 9)[-1] == 480
    assert g.ladder.changes == 5


def test_the_rung_ratios_adapt_to_a_slower_device_and_only_tracked_frames_teach_them():
    g, clock = governor(62.0)  # the full rung (48.5 ms as calibrated) under 80 % of it: it climbs there
    assert sizes(g, clock, 10)[-1] == 0
    # the device got 1.6x slower (hot, busy): the measured/predicted ratios say so and the rung drops
    run = sizes(g, clock, 48, load=1.6)
    assert run[0] == 0 and 0 not in run[4:]
    # once the window holds only slow frames: 480 px (30.5 x 1.6 = 48.8 ms) is the richest that fits
    predicted = g.predicted_rung_ms()
    np.testing.assert_allclose(predicted, 1.6 * np.array([48.5, 30.5, 23.5, 13.5]))
    assert run[-1] == 480 and predicted[0] > 0.9 * 62.0 >= predicted[1]

    # a tracked frame that relocalized (the network, a second search) is not the rung's cost, and
    # frames that run the network have their own model and ratios: the rungs' ratios do not move
    def rung_ratios():
        ratios, frame_ratios = g._paths[True][1:]
        return [list(r) for r in ratios] + [list(frame_ratios)]

    before = rung_ratios()
    slow = {"features": 300.0, "network": 200.0, "matching": 50.0, "pnp": 20.0, "total": 600.0}
    g.begin_frame(tracking=True)
    g.observe(slow, relocalized=True)
    g.begin_frame(tracking=False)
    g.observe(slow)
    assert rung_ratios() == before


def test_the_budget_stays_feasible_with_a_network_slower_than_the_budget():
    g, clock = governor(50.0, network_ms=120.0)  # the network alone is 2.4x the budget
    # tracked frames: no network; every rung's choice is predicted inside 90 % of the budget
    for _ in range(20):
        tracked_frame(g, clock)
        assert g.predicted_rung_ms()[g.ladder.index] <= 0.9 * 50.0
        assert clock.now  # the fake clock moved
    g.begin_frame(tracking=True)
    # the hierarchy after a failed tracked pass needs the network: it cannot fit, so it is not run
    assert not g.relocalization_fits(1000, 3000, 3.0, reextract=True)
    # per frame (no stream), the prior-overlap twins fit: the network runs beside the whole frame
    g.begin_frame(tracking=False)
    assert g.setting.prior_overlap and g.predicted_ms()[g.index] <= 0.9 * 50.0


def test_without_calibrated_rungs_the_tracked_frame_runs_the_profiles_rung_as_before():
    g, _ = governor(100.0, with_rungs=False)
    budget = GovernedBudget(g, tracking=True)
    assert len(g.ladder) == 0 and g.tracking_rung is None and budget.rung is None
    # the tracked path's per-setting model decides the setting, as it did
    reference, _ = governor(100.0, with_rungs=False)
    reference.begin_frame(tracking=True)
    assert g.index == reference.index
    np.testing.assert_allclose(g.predicted_ms(), reference.predicted_ms())
    # with rungs, a tracked frame's budget carries the chosen one; a frame with the network none
    g, _ = governor(100.0)
    assert GovernedBudget(g, tracking=True).rung == rungs()[1] and GovernedBudget(g).rung is None


def test_rungs_outside_the_profile_are_not_candidates():
    table = dataclasses.replace(device(), tracking_rungs=rungs())
    profile = load_profile("default").replace(governor={"enabled": True}, features={"resize_max": 400, "max_keypoints": 1000})
    g = Governor(dataclasses.replace(profile, device=table), clock=Clock())
    assert [(r.max_keypoints, r.resize_max) for r in g.ladder.rungs] == [(0, 0), (0, 400), (500, 320)]
    # at equal recall: the rung that kept more frames tracked first (a failed one relocalizes), then the cheaper
    tied = [dataclasses.replace(r, recall=1.0, tracked_share=share) for r, share in zip(rungs(), (0.8, 0.9, 0.8, 0.8))]
    g = Governor(
        dataclasses.replace(
            load_profile("default").replace(governor={"enabled": True}), device=dataclasses.replace(table, tracking_rungs=tied)
        ),
        clock=Clock(),
    )
    assert [(r.max_keypoints, r.resize_max) for r in g.ladder.rungs] == [(0, 480), (500, 320), (0, 400), (0, 0)]


# --- end to end: the localizer extracts at the rung, the tracker matches in its window ---------------
@pytest.fixture(scope="module")
def synthetic(build_synthetic_map):
    return build_synthetic_map()


def _tracker(map, budget_ms, rung_table, **stream):
    from hierloc.features import make_extractor
    from hierloc.localize.localizer import Localizer
    from hierloc.stream.tracking import Tracker

    table = dataclasses.replace(device(), tracking_rungs=rung_table)
    profile = load_profile("default").replace(
        localizer={"prior": "all"}, governor={"enabled": True, "frame_budget_ms": float(budget_ms)}, stream={"retrieval_every": 0, **stream}
    )
    profile = dataclasses.replace(profile, device=table)
    extractor = Counting(make_extractor(profile.features, profile.retrieval))
    localizer = Localizer(map, profile, extractor=extractor)
    return Tracker(localizer), extractor


def test_a_tracked_frame_extracts_and_matches_with_the_governors_rung(synthetic):
    map, queries = synthetic
    image, camera, truth = queries[0]
    table = [dataclasses.replace(r, recall=1.0 - i * 0.01) for i, r in enumerate(rungs())]
    tracker, extractor = _tracker(map, 16.0, table)  # 14.4 ms: only the 320 px rung (13.5) fits
    tracker.set_initial_pose(truth, stamp=0.0)
    result = tracker.localize(image, camera, stamp=0.1)
    assert result.prior_used == "tracking" and result.success, result.reason
    assert extractor.calls == [{"resize_max": 320, "max_keypoints": 500, "contrast_threshold": 0.02}]  # stream.contrast_threshold
    assert tracker.guided.radius == 16.0 and result.setting["resize_max"] == 320
    tracker.close()


def test_at_most_one_full_place_search_after_a_failed_guided_pass_unless_the_budget_predicts_more(synthetic):
    """An initial pose far off: the guided pass finds nothing, the tracked places' full search runs
    once; the hierarchy (the network, another place search) only when the budget predicts it fits."""
    map, queries = synthetic
    image, camera, truth = queries[0]
    wrong = truth.copy()
    wrong[:3, 3] += 50.0
    counts = {}
    for budget_ms in (1e-3, 1e5):  # nothing more fits / everything fits
        tracker, extractor = _tracker(map, budget_ms, [], resize_max=0, max_keypoints=0)  # the tracked frame at the full setting
        search = Counting(tracker.localizer.search.run)
        tracker.localizer.search.run = search
        prior = Counting(tracker.localizer.prior.start)
        tracker.localizer.prior.start = prior
        tracker.set_initial_pose(wrong, stamp=0.0)
        result = tracker.localize(image, camera, stamp=0.1)
        counts[budget_ms] = (len(search.calls), len(extractor.calls), len(prior.calls), result.prior_used)
        tracker.close()
    # one full search (the tracked places), one extraction, the frame's one prior job (the given tracked frames)
    assert counts[1e-3] == (1, 1, 1, "tracking")
    # with room: the relocalization's search too, its prior now the profile's (here: every keyframe)
    assert counts[1e5] == (2, 1, 2, "all")


def test_a_rung_is_its_own_size_whatever_the_setting_and_a_stream_never_takes_an_overlap_setting(synthetic):
    """A tight budget pushes the setting of the frames that run the hierarchy down (here to 320 px);
    the tracked frame's rung is extracted at its own size (400 px, keypoints 0: the profile's), and
    a relocalization of it extracts the setting's. A stream's governor takes no prior-overlap setting,
    calibrated ones included (the tracked frames skip the network: the previous prior is stale)."""
    from hierloc.features import make_extractor
    from hierloc.localize.localizer import Localizer
    from hierloc.stream.tracking import Tracker

    map, queries = synthetic
    image, camera, truth = queries[0]
    table = dataclasses.replace(device(), tracking_rungs=rungs())
    overlap = dataclasses.replace(table.settings[2], prior_overlap=True, recall=0.99)  # a calibrated overlap setting
    table = dataclasses.replace(table, settings=[*table.settings, overlap])
    profile = load_profile("default").replace(
        localizer={"prior": "all"}, governor={"enabled": True, "frame_budget_ms": 28.0}, stream={"retrieval_every": 0}
    )
    localizer = Localizer(map, dataclasses.replace(profile, device=table), extractor=Counting(make_extractor(profile.features)))
    tracker = Tracker(localizer)
    governor = localizer.governor
    for _ in range(3):
        GovernedBudget(governor)  # 25.2 ms: the 320 px setting (21.7), not its overlap twin (recall 0.99)
        assert not governor.setting.prior_overlap and governor.setting.resize_max == 320
    tracker.set_initial_pose(truth, stamp=0.0)
    result = tracker.localize(image, camera, stamp=0.1)
    assert result.prior_used == "tracking" and result.success, result.reason
    assert localizer.extractor.calls == [
        {"resize_max": 400, "max_keypoints": 2000, "contrast_threshold": 0.02}
    ]  # the 400 px rung (23.5 ms), above the setting
    front = localizer.front(image, camera, tracking=True)
    localizer.reprior(front)
    assert localizer.extractor.calls[-1] == {
        "resize_max": 320,
        "max_keypoints": 1000,
        "contrast_threshold": 0.02,
    }  # a relocalization: the setting's
    tracker.close()
