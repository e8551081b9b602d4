"""``hierloc-bench grow``'s cost goal (issue 29): the update against the rebuild, timed in turns."""

from types import SimpleNamespace

import pytest

from hierloc.bench import grow


def test_the_cost_goal_judges_the_median_of_the_timed_pairs():
    entries = {"update_s": 7.0, "added_share": 1.0, "added_median_position_error_m": 0.01, "recall_difference_points": {"0.05m": 0.0}}
    goals = grow._goals(dict(entries), 0.01, 10.0)
    assert goals["update_at_most_half_a_rebuild"] is False  # one pair: 7 / 10
    judged = dict(entries)
    goals = grow._goals(judged, 0.01, 10.0, [0.7, 0.45, 0.48])
    assert judged["update_over_rebuild"] == 0.48 and goals["update_at_most_half_a_rebuild"] is True
    goals = grow._goals(dict(entries), 0.01, 10.0, [0.7, 0.52, 0.45])
    assert goals["update_at_most_half_a_rebuild"] is False  # median 0.52


def test_the_floor_is_the_sessions_features_and_localization_over_the_rebuild():
    entries = {"update_s": 7.0, "added_share": 1.0, "added_median_position_error_m": 0.01, "recall_difference_points": {}}
    judged = dict(entries, update_localize_s=1.5, update_stats={"session_features_s": 2.5})
    grow._goals(judged, 0.01, 10.0)
    assert judged["floor_over_rebuild"] == 0.4
    bare = dict(entries)
    grow._goals(bare, 0.01, 10.0)  # without the stages' times: no floor
    assert "update_over_rebuild" in bare and "floor_over_rebuild" not in bare


class _Clock:
    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        return self.now


def _fake_run(monkeypatch, update_seconds):
    """grow_report over stand-ins: each build advances the clock 10 s, each repeated update returns its
    seconds from ``update_seconds``; the first update took 5 s."""
    import hierloc.build.builder as builder
    import hierloc.formats.dataset as dataset

    clock = _Clock()
    monkeypatch.setattr(grow, "time", clock)
    camera = object()
    images = [SimpleNamespace(name=f"{i:03d}.png", camera=camera, path=f"{i:03d}.png", world_from_camera=None) for i in range(6)]
    monkeypatch.setattr(dataset, "dataset_queries", lambda _: (images, "images", [], {}))
    built = SimpleNamespace(num_keyframes=3, num_points=10, num_observations=20)
    calls = {"builds": 0, "updates": []}

    def build_map(frames, profile, **options):
        calls["builds"] += 1
        clock.now += 10.0
        return built, {}

    def timed_update(*args):
        seconds = update_seconds[len(calls["updates"])]
        calls["updates"].append(args[-1])  # the adjust mode
        return seconds

    entries = {"update_s": 5.0, "added_share": 1.0, "added_median_position_error_m": 0.01}
    monkeypatch.setattr(builder, "build_map", build_map)
    monkeypatch.setattr(grow, "_update_and_measure", lambda *args: (built, dict(entries)))
    monkeypatch.setattr(grow, "_timed_update", timed_update)
    replayed = {"localized": 1, "queries": 1, "recall": {"0.05m": 1.0}, "median_position_error_m": 0.01}
    monkeypatch.setattr(grow, "_replay", lambda *args: dict(replayed))
    return calls


def test_repeats_times_the_update_and_the_rebuild_in_turns(monkeypatch):
    calls = _fake_run(monkeypatch, [4.0, 6.0])
    report = grow.grow_report("data", "halves", repeats=3, adjust="off")
    assert calls["builds"] == 4 and calls["updates"] == ["off", "off"]  # session 1, the union, then two more of it
    assert report["update_over_rebuild_runs"] == [0.5, 0.4, 0.6]
    assert report["update_over_rebuild"] == 0.5 and report["goals"]["update_at_most_half_a_rebuild"] is True


def test_one_run_times_one_pair(monkeypatch):
    calls = _fake_run(monkeypatch, [])
    report = grow.grow_report("data", "halves")
    assert calls["builds"] == 2 and calls["updates"] == []
    assert report["update_over_rebuild_runs"] == [0.5] and report["update_over_rebuild"] == 0.5


def test_repeats_below_one_are_refused_before_any_work(monkeypatch):
    calls = _fake_run(monkeypatch, [])
    with pytest.raises(ValueError, match="--repeats"):
        grow.grow_report("data", "halves", repeats=0)
    assert calls["builds"] == 0
