import pytest

from hierloc.config import load_profile
from hierloc.governor import LADDER, Governor, nearest_rung, predicted_ms


def governor(budget=451.0, min_frames=4, **profile_sections):
    profile = load_profile("default").replace(
        governor={"enabled": True, "frame_budget_ms": budget, "min_frames": min_frames}, **profile_sections
    )
    return Governor(profile)


def test_ladder_follows_the_paper_table():
    assert predicted_ms(10, 3.0) == 451.0
    assert predicted_ms(5, 3.0) == pytest.approx(278.0) and predicted_ms(20, 3.0) == pytest.approx(521.0)
    assert predicted_ms(10, 9.0) == pytest.approx(206.0) and predicted_ms(10, 0.5) == pytest.approx(910.0)
    costs = [predicted_ms(*s) for s in LADDER]
    assert costs == sorted(costs) and len(LADDER) == 9
    assert LADDER[0] == (5, 9.0) and LADDER[-1] == (20, 0.5)
    assert LADDER[nearest_rung(10, 3.0)] == (10, 3.0)
    assert LADDER[nearest_rung(12, 2.5)] == (10, 3.0)


def test_starts_at_profile_setting():
    g = governor()
    assert (g.num_prior_frames, g.epsilon) == (10, 3.0)
    g = governor(retrieval={"num_prior_frames": 20}, matching={"epsilon": 0.5})
    assert (g.num_prior_frames, g.epsilon) == (20, 0.5)


def test_degrades_when_median_over_budget_and_waits_between_steps():
    g = governor(budget=300.0, min_frames=4)
    start = g.rung
    assert [g.observe(400.0) for _ in range(3)] == ["", "", ""]  # not enough frames yet
    assert g.observe(400.0) == "degrade"
    assert g.rung == start - 1 and LADDER[g.rung] == (5, 3.0)
    # The window restarts at the new rung: three more slow frames do nothing, the fourth steps.
    assert [g.observe(400.0) for _ in range(3)] == ["", "", ""]
    assert g.observe(400.0) == "degrade"
    assert LADDER[g.rung] == (20, 9.0)


def test_one_slow_frame_does_not_move_it():
    g = governor(budget=451.0, min_frames=5)
    start = g.rung
    for t in [300, 2000, 300, 310, 320, 305, 2500, 300]:  # median well under, spikes ignored
        g.observe(t)
    # 300 ms at (10, 3): (20, 3) is predicted at 300 * 521 / 451 = 347 < 0.8 * 451: it climbs.
    assert g.rung == start + 1
    g = governor(budget=451.0, min_frames=5)
    for t in [420, 2000, 430, 410, 425]:  # under budget, richer setting would not fit: stays
        assert g.observe(t) == ""
    assert g.rung == start


def test_hysteresis_no_oscillation():
    # Frame time proportional to the paper's prediction for the current setting, 10 % faster.
    g = governor(budget=451.0, min_frames=3)
    history = []
    for _ in range(60):
        g.observe(0.9 * predicted_ms(g.num_prior_frames, g.epsilon))
        history.append(g.rung)
    # (10, 3) fits (406 ms); (20, 3) would be 469 ms > budget: stays at (10, 3) forever.
    assert set(history) == {nearest_rung(10, 3.0)}
    assert g.changes == 0


def test_saturates_at_both_ends():
    g = governor(budget=50.0, min_frames=1)
    for _ in range(20):
        g.observe(1000.0)
    assert g.rung == 0 and (g.num_prior_frames, g.epsilon) == (5, 9.0)
    g = governor(budget=10_000.0, min_frames=1)
    for _ in range(20):
        g.observe(10.0)
    assert g.rung == len(LADDER) - 1


def test_config_validation():
    from hierloc.config import ProfileError

    with pytest.raises(ProfileError, match="recover_fraction"):
        load_profile("default").replace(governor={"recover_fraction": 1.5})
