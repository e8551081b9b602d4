"""The background check's verdict by place (issue 31, ``stream.check_min_shared``): a keyframe in both, or a
retrieved one sharing enough of its points with the tracked ones, agrees; on a scripted stream with a gated network."""

from __future__ import annotations

from test_tracking import CAMERA, _background, _line_map, _run

from hierloc.stream.lookout import shares_place


def test_shares_place_counts_a_keyframe_in_both_or_one_sharing_enough_points():
    line = _line_map(6)  # keyframe k sees its own 20 points and keyframe k-1's
    assert shares_place(line, [1], [0, 1], 0.2)  # a tracked keyframe retrieved
    assert shares_place(line, [2], [0, 1], 0.2)  # keyframe 2: half of its 40 points are keyframe 1's
    assert not shares_place(line, [2], [0, 1], 0.6)
    assert not shares_place(line, [4, 5], [0, 1], 0.2)  # another place
    assert not shares_place(line, [], [0, 1], 0.2) and not shares_place(line, [2], [], 0.2)


def test_a_check_that_retrieved_the_tracked_place_but_other_keyframes_agrees():
    # the tracked frames at frame 3 are 1 and 2; the check retrieves 3, which sees keyframe 2's points
    localizer, tracker = _background([3], nearest_frames=0, covisible_frames=2)
    localizer.prior_source.gate.set()
    results = _run(tracker, 4)
    tracker.check._job[0].result(10.0)
    results += [tracker.localize(4, CAMERA, stamp=0.4)]
    assert tracker.last_check.frame == 3 and tracker.last_check.agrees
    assert [r.prior_used for r in results] == ["retrieval"] + ["tracking"] * 4  # no relocalization after it
    strict, tracker = _background([3], nearest_frames=0, covisible_frames=2, check_min_shared=0.9)
    strict.prior_source.gate.set()
    _run(tracker, 4)
    tracker.check._job[0].result(10.0)
    assert tracker.localize(4, CAMERA, stamp=0.4).prior_used == "retrieval"  # it disagreed: the hierarchy
    assert not tracker.last_check.agrees
    tracker.close()
