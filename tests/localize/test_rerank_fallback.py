"""``localizer.rerank_fallback``: a frame on its own whose places, in the order of its re-rank's verified pose, gave
no pose, or one under ``localizer.rerank_fallback_below_inliers`` inliers, searches the places of the order the re-rank
was given, and the pose with more inliers stands (issue 32: a wrong verified pose moved the right keyframe out of the
prior frames)."""

from __future__ import annotations

import numpy as np
import pytest
from test_rerank import FAR, NEAR, FixedSource, _rerank, two_keyframe_scene

from hierloc.config import ProfileError, load_profile
from hierloc.localize.localizer import Localizer
from hierloc.localize.places import SearchOutcome
from hierloc.localize.priors import PriorStage


def test_a_verified_reorder_keeps_the_order_it_was_given():
    map, features = two_keyframe_scene()
    rerank = _rerank(map, "pose")
    np.testing.assert_array_equal(rerank.reorder(np.array([FAR, NEAR]), features, 2), [NEAR, FAR])
    np.testing.assert_array_equal(rerank.last["given"], [FAR, NEAR])
    assert rerank.last["given"].dtype == np.int32
    np.testing.assert_array_equal(rerank.reorder(np.array([FAR, NEAR]), features, 1), [NEAR])
    np.testing.assert_array_equal(rerank.last["given"], [FAR])  # as many as the prior frames asked for
    unverified, few = two_keyframe_scene(consistent=5, inconsistent=50)
    weak = _rerank(unverified, "pose")
    weak.reorder(np.array([FAR, NEAR]), few, 2)
    assert "given" not in weak.last  # nothing was reordered


@pytest.mark.parametrize("concurrent", [False, True])
def test_the_job_gives_the_prior_frames_before_the_reorder(concurrent):
    map, features = two_keyframe_scene()
    stage = PriorStage(FixedSource([FAR, NEAR]), concurrent, fusion=_rerank(map, "pose"))
    gray = np.zeros((8, 8), np.uint8)
    try:
        job = stage.start(gray, 2)
        np.testing.assert_array_equal(job.wait(None, features), [NEAR, FAR])
        np.testing.assert_array_equal(job.unreranked, [FAR, NEAR])
        bare = stage.start(gray, 2)  # no features: no re-rank, nothing before it
        bare.wait(None, None)
        assert bare.unreranked is None
        given = stage.start(gray, 2, given=np.array([NEAR], np.int32))
        given.wait(None, features)
        assert given.unreranked is None
    finally:
        stage.close()


def _localizer(templering_map, fallback: bool = True, below: int = 100):
    from hierloc.map import Map

    map = Map.load(templering_map)
    # no re-rank pose taken: the frame forms its places and searches them
    options = {"rerank_pose_min_inliers": 0, "rerank_fallback": fallback, "rerank_fallback_below_inliers": below}
    profile = load_profile("default").replace(localizer=options)
    return Localizer(map, profile, prior_source=FixedSource(np.arange(map.num_keyframes)))


def _front(localizer, dataset, unreranked):
    from hierloc.formats.queries import load_dataset_queries

    name, camera = load_dataset_queries(dataset("templering"))[0]
    front = localizer.front(dataset("templering") / "images" / name, camera)
    assert front.posed is None and front.places  # places formed for the search
    front.unreranked = np.asarray(unreranked, np.int32)
    return front


def _failing_first(localizer):
    """The search fails on its first call (the re-ranked order's places) and searches for real after."""
    real, calls = localizer.search.run, []

    def run(features, places, budget):
        calls.append([p.prior_frames.copy() for p in places])
        if len(calls) == 1:
            return SearchOutcome(reason="pooled: RANSAC found 8 inliers (< 12)", tried=len(places))
        return real(features, places, budget)

    localizer.search.run = run
    return calls


def test_a_failed_search_is_tried_again_in_the_order_before_the_reorder(templering_map, dataset):
    localizer = _localizer(templering_map)
    try:
        front = _front(localizer, dataset, [3, 2, 1, 0])
        calls = _failing_first(localizer)
        result = localizer.finish(front, localizer.search_places(front))
        assert len(calls) == 2 and result.success and result.path == "places"
        np.testing.assert_array_equal(result.prior_frames, [3, 2, 1, 0])  # the record gives what found the pose
        assert set(np.concatenate(calls[1]).tolist()) <= set(range(localizer.map.num_keyframes))
        assert result.places_tried >= 2  # the failed search's places count too
    finally:
        localizer.close()


def test_a_second_failure_keeps_the_first_search_and_says_both(templering_map, dataset):
    localizer = _localizer(templering_map)
    try:
        front = _front(localizer, dataset, [3, 2, 1, 0])
        prior = front.prior.copy()
        localizer.search.run = lambda f, places, b: SearchOutcome(reason="pooled: no valid pose", tried=len(places))
        result = localizer.finish(front, localizer.search_places(front))
        assert not result.success
        assert result.reason == "pooled: no valid pose; before the re-rank's order: pooled: no valid pose"
        np.testing.assert_array_equal(result.prior_frames, prior)
    finally:
        localizer.close()


@pytest.mark.parametrize("why", ["off", "tracked", "no time", "no order"])
def test_no_second_search_where_it_does_not_apply(templering_map, dataset, why):
    localizer = _localizer(templering_map, fallback=why != "off")
    try:
        front = _front(localizer, dataset, [3, 2, 1, 0])
        if why == "tracked":  # a stream's tracker: its relocalization is its one full search (issue 31, item 5)
            localizer.frames_on_their_own = False
        elif why == "no time":
            front.budget.search_fits = lambda points, keypoints: False
        elif why == "no order":  # the re-rank verified no pose, or its order was the prior's already
            front.unreranked = None
        calls = _failing_first(localizer)
        result = localizer.finish(front, localizer.search_places(front))
        assert len(calls) == 1 and not result.success
    finally:
        localizer.close()


def _weak_first(localizer, first_inliers: int, second_inliers: int | None):
    """The real search, its pose's inlier count set to ``first_inliers`` on the first call and to ``second_inliers``
    on the second (None: the second's own)."""
    real, calls = localizer.search.run, []

    def run(features, places, budget):
        calls.append([p.prior_frames.copy() for p in places])
        outcome = real(features, places, budget)
        assert outcome.estimate is not None  # templering: every search gives a pose
        count = first_inliers if len(calls) == 1 else second_inliers
        if count is not None:
            outcome.estimate.num_inliers = count
        return outcome

    localizer.search.run = run
    return calls


def test_a_weak_pose_is_searched_again_and_the_pose_with_more_inliers_stands(templering_map, dataset):
    localizer = _localizer(templering_map, below=100)
    try:
        front = _front(localizer, dataset, [3, 2, 1, 0])
        calls = _weak_first(localizer, 40, None)
        result = localizer.finish(front, localizer.search_places(front))
        assert len(calls) == 2 and result.success and result.num_inliers > 40
        np.testing.assert_array_equal(result.prior_frames, [3, 2, 1, 0])  # the second search's prior found it
        assert result.places_tried >= 2
        front = _front(localizer, dataset, [3, 2, 1, 0])
        prior = front.prior.copy()
        calls = _weak_first(localizer, 40, 25)  # the second pose is weaker: the first stands
        result = localizer.finish(front, localizer.search_places(front))
        assert len(calls) == 2 and result.success and result.num_inliers == 40 and result.reason == ""
        np.testing.assert_array_equal(result.prior_frames, prior)
        assert result.places_tried >= 2  # both searches' places count
    finally:
        localizer.close()


@pytest.mark.parametrize("first, below", [(100, 100), (40, 0)])
def test_a_pose_at_the_bar_or_with_the_bar_off_is_not_searched_again(templering_map, dataset, first, below):
    localizer = _localizer(templering_map, below=below)
    try:
        front = _front(localizer, dataset, [3, 2, 1, 0])
        calls = _weak_first(localizer, first, None)
        result = localizer.finish(front, localizer.search_places(front))
        assert len(calls) == 1 and result.success and result.num_inliers == first
    finally:
        localizer.close()


def test_an_order_equal_to_the_prior_is_not_searched_again():
    from hierloc.localize.localizer import Front

    class Job:
        verified, unreranked = None, np.array([1, 2], np.int32)

    front = Front(np.zeros((4, 4), np.uint8), features=[], budget=None)
    localizer = Localizer.__new__(Localizer)
    localizer._rerank_pose = lambda front: object()  # posed: no places formed
    localizer._with_prior(front, np.array([1, 2], np.int32), Job())
    assert front.unreranked is None
    localizer._with_prior(front, np.array([2, 1], np.int32), Job())
    np.testing.assert_array_equal(front.unreranked, [1, 2])


def test_the_option_is_a_boolean_and_its_bar_a_count(tmp_path):
    assert load_profile("default").localizer.rerank_fallback is True
    assert load_profile("default").localizer.rerank_fallback_below_inliers == 100
    path = tmp_path / "p.yaml"
    path.write_text("localizer:\n  rerank_fallback: 3\n")
    with pytest.raises(ProfileError, match="rerank_fallback"):
        load_profile(path)
    path.write_text("localizer:\n  rerank_fallback_below_inliers: -1\n")
    with pytest.raises(ProfileError, match="rerank_fallback_below_inliers"):
        load_profile(path)
