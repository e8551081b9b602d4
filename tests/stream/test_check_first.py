"""Issue 31: the background check's first pass (``stream.check_first``, :class:`hierloc.stream.lookout.BackgroundCheck`):
the keyframe thumbnails first, the network only where their frames do not agree with the tracked ones."""

from __future__ import annotations

import logging
import threading

import cv2
import numpy as np
import pytest
from helpers import map_with_descriptors
from test_tracking import CAMERA, GatedSource, ScriptedLocalizer, _config, _smooth

from hierloc.config import ProfileError, RetrievalConfig, load_profile
from hierloc.localize.priors import ThumbnailFirst
from hierloc.localize.retrieval import with_thumbnail_arrays
from hierloc.localize.thumbnail import thumbnail_descriptor
from hierloc.stream.lookout import BackgroundCheck
from hierloc.stream.tracking import Tracker


class Counted:
    """A prior source that answers ``frames`` and records each call (and whether it had a second core)."""

    def __init__(self, frames):
        self.frames = np.asarray(frames, np.int32)
        self.calls = []

    def prior_frames(self, gray, num):
        from hierloc import threads

        self.calls.append(threads.second_core() is not None)
        return self.frames[:num]


def _maps(count: int = 4):
    """A map with keyframe descriptors, and the same map with keyframe thumbnails too."""
    rng = np.random.default_rng(3)
    images = [cv2.GaussianBlur(rng.integers(0, 256, (48, 64), dtype=np.uint8), (5, 5), 0) for _ in range(count)]
    plain = map_with_descriptors(rng.standard_normal((count, 16)).astype(np.float32), pca_dim=512)
    return plain, with_thumbnail_arrays(plain, np.stack([thumbnail_descriptor(image) for image in images]), RetrievalConfig())


def _check(first, network, tracked=(1, 2)):
    """One check of a 4x4 frame against ``tracked`` (agreeing: a retrieved frame among them), its verdict."""
    check = BackgroundCheck(network, 3, first=first)
    try:
        assert check.start(np.zeros((4, 4), np.uint8), 5, 0, np.asarray(tracked))
        return check.take(wait=True), check
    finally:
        check.close()


def _stream(tracker, count):
    """``count`` frames, each pending check let finish before the next frame (a real frame is longer than a check)."""
    results = []
    for i in range(count):
        results.append(tracker.localize(i, CAMERA, stamp=0.1 * i))
        if tracker.check.pending:
            tracker.check._job[0].result(10.0)
    return results


def test_a_first_pass_that_agrees_is_the_verdict_and_the_network_does_not_run():
    first, network = Counted([2, 7, 9]), Counted([8])
    verdict, check = _check(first, network)
    assert verdict.agrees and verdict.by == "first" and verdict.frame == 5
    assert verdict.retrieved.dtype == np.int32 and verdict.retrieved.tolist() == [2, 7, 9]
    assert len(first.calls) == 1 and network.calls == []
    assert check.counts() == {"by_first_pass": 1, "by_network": 0}


def test_a_first_pass_that_disagrees_leaves_the_verdict_to_the_network():
    for answer, agrees in (([1, 4], True), ([6], False)):
        first, network = Counted([7, 9]), Counted(answer)
        verdict, check = _check(first, network)
        assert verdict.by == "network" and verdict.agrees is agrees and verdict.retrieved.tolist() == answer
        assert len(first.calls) == 1 and len(network.calls) == 1
        assert (check.by_first, check.by_network) == (0, 1)
    verdict, check = _check(None, Counted([6]))  # no first pass: the network, as before
    assert verdict.by == "network" and not verdict.agrees and check.by_network == 1


def test_an_empty_first_pass_disagrees_and_the_network_decides():
    verdict, check = _check(Counted([]), Counted([2]))
    assert verdict.by == "network" and verdict.agrees and check.by_first == 0


def test_only_the_network_holds_a_core(monkeypatch):
    """The thumbnail's search is cheap: the frame's split kernels keep both cores while it runs; the network
    withholds the second (:func:`hierloc.threads.holding_a_core`)."""
    from hierloc import threads

    monkeypatch.setattr(threads, "_split_pool", None)
    monkeypatch.setattr(threads, "_split_decided", False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 2)
    first, network = Counted([9]), Counted([1])
    _check(first, network)
    assert first.calls == [True] and network.calls == [False]
    assert threads._background_jobs == 0


def test_a_tracker_whose_checks_agree_by_thumbnail_never_runs_the_network_in_the_background():
    localizer = ScriptedLocalizer(_smooth(10))
    localizer.prior_source = GatedSource([5])  # would disagree, and blocks until released: it must not be asked
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=3, nearest_frames=0, covisible_frames=2))
    tracker.check.first = Counted([1, 2])  # the tracked frames: every check agrees
    try:
        results = _stream(tracker, 10)
        assert [r.prior_used for r in results] == ["retrieval"] + ["tracking"] * 9
        assert tracker.last_check.by == "first" and tracker.last_check.agrees
        last = tracker.check.take(wait=True)  # the check of the last frame: no frame after it took it
        assert last.by == "first" and last.agrees
        assert localizer.prior_source.seen == [] and tracker.check.by_first == 3 and tracker.check.by_network == 0
    finally:
        localizer.prior_source.gate.set()
        tracker.close()


def test_a_tracker_whose_thumbnail_disagrees_asks_the_network_and_follows_its_verdict():
    localizer = ScriptedLocalizer(_smooth(8))
    localizer.prior_source = GatedSource([5])  # the network disagrees too
    localizer.prior_source.gate.set()
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=3, nearest_frames=0, covisible_frames=2))
    tracker.check.first = Counted([4])
    try:
        results = _stream(tracker, 6)
        assert localizer.prior_source.seen == [3] and tracker.check.by_network == 1
        assert results[4].prior_used == "retrieval"  # the network's disagreement: the hierarchy next
    finally:
        tracker.close()


def test_the_first_pass_is_the_maps_thumbnails_unless_off_or_the_map_has_none(caplog):
    profile = load_profile("default")
    assert profile.stream.check_first == "thumbnail"
    without, with_thumbnails = _maps()
    first = BackgroundCheck.first_pass(with_thumbnails, profile)
    assert isinstance(first, ThumbnailFirst)
    assert BackgroundCheck.first_pass(with_thumbnails, profile.replace(stream={"check_first": "none"})) is None
    with caplog.at_level(logging.INFO, logger="hierloc"):
        assert BackgroundCheck.first_pass(without, profile) is None
    assert "no keyframe thumbnails" in caplog.text


def test_the_check_first_field_is_validated(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("base: default\nname: bad\nstream:\n  check_first: network\n")
    with pytest.raises(ProfileError, match="check_first"):
        load_profile(str(path))


def test_the_first_pass_runs_in_the_checks_thread():
    """The frame's own thread never waits for the thumbnail: the first pass runs in the check's worker."""
    seen = []

    class Where(Counted):
        def prior_frames(self, gray, num):
            seen.append(threading.current_thread().name)
            return super().prior_frames(gray, num)

    _check(Where([1]), Counted([1]))
    assert len(seen) == 1 and seen[0].startswith("hierloc-check")
