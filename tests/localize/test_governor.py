"""Governor v2: decisions on injected stage costs and an injected clock (no timing)."""

import dataclasses

import numpy as np
import pytest
from helpers import device

from hierloc.config import (
    ProfileError,
    load_profile,
)
from hierloc.localize.costs import CostModel
from hierloc.localize.governor import MIN_POSE_ITERATIONS, Governor


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def make(budget=100.0, min_frames=3, features=None, **governor):
    sections = {
        "governor": {"enabled": True, "frame_budget_ms": budget, "min_frames": min_frames, **governor},
        "device": dataclasses.asdict(device()),
    }
    if features:
        sections["features"] = features
    profile = load_profile("default").replace(**sections)
    clock = Clock()
    return Governor(profile, clock=clock), clock


def model_timings(g, factor=1.0):
    """The stage times the model predicts for the current setting, times ``factor``."""
    front, clustering, matching, pnp = g.model.stages_ms(g.setting) * factor
    return {
        "features": front,
        "network": 0.0,
        "clustering": clustering,
        "matching": matching,
        "pnp": pnp,
        "total": front + clustering + matching + pnp,
    }


def run(g, frames, factor):
    used = []
    for _ in range(frames):
        used.append(g.begin_frame().resize_max)
        g.observe(model_timings(g, factor))
    return used


def test_cost_model_exact_values():
    model = CostModel(device(), with_network=True, concurrent=True)
    rich = device().settings[0]
    # front = max(5 + 100 * 0.3072, 10) = 35.72; matching 1 + 2 * 2000 * 5000 / 1e6 = 21; pnp 1 + 10 * 3 = 31
    np.testing.assert_allclose(model.stages_ms(rich), [35.72, 0.5, 21.0, 31.0])
    sequential = CostModel(device(), with_network=True, concurrent=False)
    assert sequential.front_ms(0.3072, 2000) == pytest.approx(45.72)
    assert CostModel(device(), with_network=False).front_ms(0.3072, 2000) == pytest.approx(35.72)
    # ε between calibrated values takes the nearest (on log(1 + ε))
    assert model.matching_place_ms(8.0, 1000, 1000) == pytest.approx(0.5 + 2.5)
    assert CostModel(dataclasses.replace(device(), matching=[])).matching_place_ms(3.0, 10, 10) == 0.0


def test_most_accurate_setting_that_fits_and_stays_on_constant_load():
    g, _ = make(budget=100.0)  # rich setting predicted 88 ms < 0.9 * 100
    assert [s.recall for s in g.settings] == [0.9, 0.8, 0.6] * 2  # most accurate first, then the overlap twins
    assert [s.prior_overlap for s in g.settings] == [False] * 3 + [True] * 3
    used = run(g, 60, 1.0)
    assert set(used) == {640} and g.changes == 0


def test_steps_down_on_overrun():
    g, _ = make(budget=100.0)
    used = run(g, 30, 2.0)  # the device is twice as slow as calibrated: 176 ms at the rich setting
    assert used[0] == 640 and used[-1] < 640
    assert g.changes >= 1
    # and it picked the most accurate setting that fits at twice the cost, not the cheapest
    predicted = g.predicted_ms()
    fitting = np.flatnonzero(predicted <= 0.9 * 100.0)
    assert g.index == fitting[0]


def test_steps_up_on_headroom_after_min_frames_only():
    g, _ = make(budget=100.0, min_frames=5)
    g.index = len(g.settings) - 1  # start at the cheapest
    used = run(g, 12, 0.5)  # half the calibrated cost: the rich one (44 ms) fits under 0.8 * 100
    assert used[:5] == [320] * 5  # no climb before min_frames frames at the setting
    assert used[-1] == 640


def test_no_flapping_between_recover_and_target():
    # Budget where the rich setting is predicted between recover (0.8) and target (0.9) share:
    # it neither climbs to it nor, once there, leaves it.
    g, _ = make(budget=104.0, min_frames=2)  # 88 ms: 0.846 of the budget
    assert run(g, 40, 1.0) == [640] * 40
    g, _ = make(budget=104.0, min_frames=2)
    g.index = 1
    used = run(g, 40, 1.0)
    assert set(used) == {480} and g.changes == 0


def test_noisy_load_changes_rarely():
    g, _ = make(budget=100.0, min_frames=4)
    rng = np.random.default_rng(0)
    for _ in range(200):
        g.begin_frame()
        g.observe(model_timings(g, float(rng.uniform(0.9, 1.1))))
    assert g.changes <= 4


def test_respects_profile_limits_and_saturates():
    g, _ = make(budget=100.0, features={"max_keypoints": 1000})
    assert all(s.max_keypoints <= 1000 for s in g.settings) and g.num_regular == 2 and len(g.settings) == 4
    g, _ = make(budget=1.0)  # nothing fits: the cheapest, and never anything else
    used = run(g, 20, 1.0)
    assert used[-1] == 320 and set(used[1:]) == {320}
    with pytest.raises(ProfileError, match="no setting within the profile's limits"):
        make(features={"max_keypoints": 400})


def test_in_frame_deadline_with_injected_clock():
    g, clock = make(budget=100.0)
    g.begin_frame()
    assert g.place_fits(2000, 5000, 3.0, places_tried=0)  # the first place is always tried
    assert g.place_fits(2000, 5000, 3.0, places_tried=1)  # 0 ms elapsed: 22 ms fits in 90
    clock.now += 0.075  # 75 ms gone: 15 left, the next place needs 21 + 1.15
    assert not g.place_fits(2000, 5000, 3.0, places_tried=1)
    assert g.place_fits(2000, 100, 3.0, places_tried=1)  # a small place (1.4 + 1.15 ms) still fits
    # RANSAC gets the time left: (15 - 1) ms / (10 * 300 / 1e6 ms per iteration) = 4,666
    assert g.pose_iterations(300, 10000) == 4666
    clock.now += 0.040  # over the target: the floor
    assert g.pose_iterations(300, 10000) == MIN_POSE_ITERATIONS
    g, clock = make(budget=100.0, deadline=False)
    g.begin_frame()
    clock.now += 10.0
    assert g.place_fits(2000, 5000, 3.0, places_tried=3) and g.pose_iterations(300, 10000) == 10000


def test_records_measured_ratios_per_stage():
    g, _ = make(budget=1000.0)
    g.begin_frame()
    timings = model_timings(g, 1.0)
    timings["matching"] *= 3.0
    timings["total"] += 2.0 * g.model.stages_ms(g.setting)[2]
    g.observe(timings)
    np.testing.assert_allclose(g.stage_ratios(), [1.0, 1.0, 3.0, 1.0])
    # the medians are cached between frames and follow every observed one: matching 3, 3 and 1 -> 3
    assert g.stage_ratios() is g.stage_ratios()
    g.begin_frame()
    g.observe(timings)
    g.begin_frame()
    g.observe(model_timings(g, 1.0))
    np.testing.assert_allclose(g.stage_ratios(), [1.0, 1.0, 3.0, 1.0])
    g.begin_frame()
    g.observe(model_timings(g, 1.0))  # 3, 3, 1, 1: the median of four is the middle pair's mean
    np.testing.assert_allclose(g.stage_ratios(), [1.0, 1.0, 2.0, 1.0])
    with pytest.raises(ValueError):
        g.stage_ratios()[2] = 5.0  # shared between callers: read-only


def test_the_tail_quantile_is_numpys_to_the_last_bit():
    from hierloc.localize.governor import _quantile, tail_of

    rng = np.random.default_rng(3)
    for _ in range(500):
        values = list(rng.lognormal(0.0, 0.5, int(rng.integers(4, 40))))
        q = float(rng.choice([0.5, 0.8, 0.9, 0.95, rng.random()]))
        assert _quantile(values, q) == float(np.quantile(values, q))
    assert _quantile([1.0, 2.0, 3.0, 4.0], 0.5) == 2.5 and _quantile([1.0, 2.0, 3.0, 4.0], 1.0) == 4.0
    assert tail_of([1.0, 1.0, 1.0], 0.9) == 1.0  # fewer than four: no tail yet
    assert tail_of([9.0] * 4, 0.9) == 4.0 and tail_of([0.1] * 4, 0.9) == 0.5  # clipped


def test_device_validation_names_the_key():
    bad = dataclasses.asdict(device())
    bad["settings"][1]["recall"] = 1.5
    with pytest.raises(ProfileError, match=r"device\.settings\[1\]\.recall"):
        load_profile("default").replace(device=bad)
    bad = dataclasses.asdict(device())
    bad["matching"][0]["per_mpair_ms"] = -1.0
    with pytest.raises(ProfileError, match=r"device\.matching\[0\]"):
        load_profile("default").replace(device=bad)
    with pytest.raises(ProfileError, match="recover_fraction"):
        load_profile("default").replace(governor={"recover_fraction": 0.95, "target_fraction": 0.9})


def test_a_reference_only_device_table_cannot_plan_a_budget(tmp_path):
    """``reference_only`` (a published table such as the paper's TX2) is refused for a frame budget:
    it was read and ignored before (issue 27 item 7)."""
    from importlib.resources import files

    from hierloc.config import ProfileError, load_profile
    from hierloc.localize.governor import budget_profile

    measured = (files("hierloc.profiles") / "devices" / "x86-2core.yaml").read_text()
    assert "reference_only: false" in measured
    reference = tmp_path / "tx2.yaml"
    reference.write_text(measured.replace("reference_only: false", "reference_only: true"))
    assert budget_profile(load_profile("default"), 100.0, "x86-2core").governor.enabled  # a measured table plans
    with pytest.raises(ProfileError, match=r"tx2.yaml\) is a published reference table"):
        budget_profile(load_profile("default"), 100.0, str(reference))


def _slow_network_timings(g, network_ms):
    """What a frame costs on the fake device with a network of ``network_ms``: beside the features
    it bounds the front, unless the setting uses the previous frame's prior (the overlap)."""
    timings = model_timings(g)
    features = timings["features"]
    front = features if g.setting.prior_overlap else max(features, network_ms)
    timings["features"], timings["network"] = features, 0.0 if g.setting.prior_overlap else network_ms
    timings["total"] += front - features
    return timings


def test_a_network_slower_than_the_budget_leaves_the_budget_feasible():
    """The network (300 ms) alone overruns the 100 ms budget: the governor takes the richest setting
    whose prior is the previous frame's (the network beside the whole frame), and the frames stay
    inside the budget (a fake clock: frame time = the device's stage costs)."""
    slow = dataclasses.replace(device(), network_ms=300.0)
    profile = load_profile("default").replace(
        governor={"enabled": True, "frame_budget_ms": 100.0, "min_frames": 3}, device=dataclasses.asdict(slow)
    )
    clock = Clock()
    g = Governor(profile, clock=clock)
    inside = 0
    for _ in range(40):
        setting = g.begin_frame()
        timings = _slow_network_timings(g, 300.0)
        clock.now += timings["total"] / 1e3
        inside += timings["total"] <= g.budget_ms
        g.observe(timings)
        assert setting.prior_overlap
    assert inside / 40 >= 0.95 and g.setting.recall == 0.9  # the richest one fits without the network in the way
    # a network that fits: the frame's own prior, as before
    fast, _ = make(budget=100.0)
    assert not fast.begin_frame().prior_overlap
    # a tracker's governor never takes the twins (a tracked stream's prior would be stale): infeasible, the cheapest
    g = Governor(profile, clock=Clock())
    g.allow_overlap = False
    assert not g.begin_frame().prior_overlap and g.setting.resize_max == 320


def test_a_relocalization_after_a_failed_tracked_pass_needs_the_network_and_a_place_to_fit():
    g, clock = make(budget=100.0)
    g.begin_frame()
    # network 10 + matching 1 + 2 * 2000 * 5000 / 1e6 + PnP 1 + 10 * 300 * 50 / 1e6: 32.15 ms of the 90 left
    assert g.relocalization_fits(2000, 5000, 3.0)
    clock.now += 0.060  # 30 ms left
    assert not g.relocalization_fits(2000, 5000, 3.0)
    assert g.relocalization_fits(2000, 1000, 3.0)  # 10 + 5 + 1.15


def test_the_in_frame_clock_starts_where_the_callers_frame_began():
    """A stream's tracker does its own work before the localizer's (``Localizer.enter_frame``): the budget's
    time left counts from then, not from the governor's ``begin_frame``."""
    g, clock = make(budget=100.0)
    clock.now = 10.0
    g.begin_frame()
    assert g.remaining_ms() == pytest.approx(g.config.target_fraction * 100.0)
    clock.now = 20.0
    g.begin_frame(started=20.0 - 0.030)  # the caller's frame began 30 ms ago
    assert g.remaining_ms() == pytest.approx(g.config.target_fraction * 100.0 - 30.0)
    assert g.deadline() == pytest.approx(19.97 + g.config.target_fraction * 0.1)
