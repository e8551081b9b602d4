"""``retrieval.cascade`` (issue 31 item 3): the thumbnail's candidates re-ranked first, the network only for
the frames where they verify no pose (:class:`hierloc.localize.priors.ThumbnailFirst`, ``_CascadeJob``)."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from helpers import StubModel, map_with_descriptors
from test_rerank import FAR, NEAR, FixedSource, _rerank, two_keyframe_scene

from hierloc.config import ProfileError, RetrievalConfig, load_profile
from hierloc.localize.priors import PriorStage, ThumbnailFirst, make_first_pass, make_fusion
from hierloc.localize.retrieval import RetrievalPrior, project, with_thumbnail_arrays
from hierloc.localize.thumbnail import thumbnail_descriptor

GRAY = np.zeros((8, 8), np.uint8)


def _images(count: int, seed: int = 3) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [cv2.GaussianBlur(rng.integers(0, 256, (48, 64), dtype=np.uint8), (5, 5), 0) for _ in range(count)]


def _thumbnail_map(count: int = 6):
    images = _images(count)
    descriptors = np.random.default_rng(4).standard_normal((count, 16)).astype(np.float32)
    thumbnails = np.stack([thumbnail_descriptor(image) for image in images])
    return with_thumbnail_arrays(map_with_descriptors(descriptors, pca_dim=512), thumbnails, RetrievalConfig()), images


def _scene_with_retrieval(thumbnails: bool = True):
    """two_keyframe_scene's map (its vocabulary: the re-rank can run) with global descriptors and thumbnails."""
    from hierloc.localize.retrieval import fit_pca

    map, _ = two_keyframe_scene()
    descriptors = np.random.default_rng(1).standard_normal((2, 16)).astype(np.float32)
    mean, components = fit_pca(descriptors, 512)
    map = map.with_arrays(
        keyframe_global_descriptors=descriptors,
        pca_mean=mean,
        pca_components=components,
        keyframe_global_pca=project(descriptors, mean, components),
    )
    map.metadata["global_descriptor"] = {"model": "stub", "dim": 16, "descriptor_space": "space-a"}
    if not thumbnails:
        return map
    return with_thumbnail_arrays(map, np.stack([thumbnail_descriptor(image) for image in _images(2)]), RetrievalConfig())


def test_the_first_pass_ranks_keyframes_by_their_thumbnails_cosine():
    m, images = _thumbnail_map()
    first = ThumbnailFirst(m, RetrievalConfig())
    query = project(thumbnail_descriptor(images[4]), m.thumbnail_pca_mean, m.thumbnail_pca_components)[0]
    expected = np.argsort(-(np.asarray(m.keyframe_thumbnail_pca) @ query), kind="stable")
    ranked = first.prior_frames(images[4], 6)
    assert ranked.dtype == np.int32 and ranked.shape == (6,)
    assert ranked[0] == 4 and ranked.tolist() == expected.tolist()  # the keyframe of the same image first
    assert first.prior_frames(images[4], 2).tolist() == expected[:2].tolist()
    assert first.last_timings["global_search"] >= 0.0


class CountingSource(FixedSource):
    """The network: its ranking, and each call's ``alone``."""

    def __init__(self, ranking):
        super().__init__(ranking)
        self.calls: list[bool] = []
        self.last_timings = {"network": 7.0, "global_search": 1.0}

    def prior_frames(self, gray, num, alone=False):
        self.calls.append(alone)
        return super().prior_frames(gray, num)


def _stage(bar: int, network=(FAR, NEAR), first=(NEAR, FAR)):
    map, features = two_keyframe_scene()  # NEAR's 40 points are the query's true projections, FAR's 50 random
    source = CountingSource(list(network))
    thumbnail = FixedSource(list(first))
    thumbnail.last_timings = {"global_search": 0.5}
    return PriorStage(source, False, fusion=_rerank(map, "pose"), first=thumbnail, first_bar=bar), source, features


def test_a_first_pass_that_verifies_a_pose_stands_and_the_network_never_runs():
    stage, source, features = _stage(bar=30)
    job = stage.start(GRAY, 2)
    np.testing.assert_array_equal(job.wait(None, features), [NEAR, FAR])
    assert source.calls == [] and job.first_pass
    assert job.verified is not None and job.verified["inliers"] >= 30 and "point_ids" in job.verified


def test_under_the_bar_the_network_runs_once_alone_and_its_candidates_are_reranked():
    stage, source, features = _stage(bar=1000, first=(FAR,))  # the thumbnail found only the wrong keyframe
    job = stage.start(GRAY, 2)
    prior = job.wait(None, features)
    assert source.calls == [True] and not job.first_pass
    # as the stage without a cascade re-ranks the network's candidates
    plain = PriorStage(CountingSource([FAR, NEAR]), False, fusion=_rerank(two_keyframe_scene()[0], "pose"))
    np.testing.assert_array_equal(prior, plain.start(GRAY, 2).wait(None, features))
    np.testing.assert_array_equal(prior, [NEAR, FAR])
    assert job.verified is not None and job.verified["verified"]


def test_the_first_passs_time_counts_in_the_frames_global_search():
    from hierloc.profiler import Profiler

    stage, source, features = _stage(bar=1000, first=(FAR,))
    profiler = Profiler(8)
    profiler.begin_frame()
    stage.start(GRAY, 2).wait(profiler, features)
    profiler.end_frame()
    timings = profiler.frame_ms()
    assert timings["network"] == pytest.approx(7.0, abs=1e-3)
    assert timings["global_search"] > 1.0 + 0.5  # the network's search, the thumbnail's, both re-ranks


def test_empty_input_a_given_prior_and_the_overlap_take_no_first_pass():
    stage, source, features = _stage(bar=30)
    no_keypoints = type(features)(np.zeros((0, 2)), np.zeros((0, 128), np.uint8), np.zeros(0, np.float32), features.camera, 1.0)
    job = stage.start(GRAY, 2)
    np.testing.assert_array_equal(job.wait(None, no_keypoints), [FAR, NEAR])  # nothing to verify: the network's order
    assert source.calls == [True] and job.verified is None
    given = stage.start(GRAY, 2, given=np.array([FAR], np.int32))
    np.testing.assert_array_equal(given.wait(None, features), [FAR])
    assert source.calls == [True]
    overlapped = stage.start(GRAY, 2, overlap=True)  # the governor's prior overlap: the network's job as before
    overlapped.wait(None, features)
    assert source.calls == [True, False]


@pytest.mark.parametrize(
    "change, why",
    [
        ({"retrieval": {"cascade": "none"}}, None),
        ({"retrieval": {"rerank": "inliers"}}, "re-rank's pose"),
        ({"localizer": {"rerank_pose_min_inliers": 0}}, "re-rank's pose"),
    ],
)
def test_the_first_pass_is_used_only_where_it_can_stand_for_the_network(change, why, caplog):
    m = _scene_with_retrieval()
    profile = load_profile("default").replace(**change)
    source = RetrievalPrior(m, profile, model=StubModel(16))
    with caplog.at_level(logging.INFO, logger="hierloc"):
        first = make_first_pass(m, profile, source, make_fusion(m, profile), governed=False)
    assert first is None
    assert (why is None and "cascade" not in caplog.text) or (why in caplog.text and "cascade" in caplog.text)


def test_a_governor_a_baseline_source_or_a_map_without_thumbnails_take_none(caplog):
    m = _scene_with_retrieval()
    profile = load_profile("default")
    fusion = make_fusion(m, profile)
    source = RetrievalPrior(m, profile, model=StubModel(16))
    assert isinstance(make_first_pass(m, profile, source, fusion, governed=False), ThumbnailFirst)
    assert source.alone() is source.model  # a given model: its own session stands alone
    with caplog.at_level(logging.INFO, logger="hierloc"):
        assert make_first_pass(m, profile, source, fusion, governed=True) is None
    assert "governor" in caplog.text
    assert make_first_pass(m, profile, FixedSource([0]), fusion, governed=False) is None
    bare = _scene_with_retrieval(thumbnails=False)
    with caplog.at_level(logging.INFO, logger="hierloc"):
        assert make_first_pass(bare, profile, RetrievalPrior(bare, profile, model=StubModel(16)), make_fusion(bare, profile), False) is None
    assert "no keyframe thumbnails" in caplog.text


def test_the_fields_are_validated(tmp_path):
    path = tmp_path / "p.yaml"
    for text, field in (("retrieval:\n  cascade: network\n", "cascade"), ("retrieval:\n  cascade_min_inliers: 0\n", "cascade_min_inliers")):
        path.write_text(text)
        with pytest.raises(ProfileError, match=field):
            load_profile(path)
    default = load_profile("default").retrieval
    assert (default.cascade, default.cascade_min_inliers) == ("thumbnail", 250)
    assert load_profile("paper").retrieval.cascade == "none"


def test_a_first_pass_that_rarely_stands_gives_way_to_the_network_beside_the_features_and_is_tried_again():
    from hierloc.localize.priors import CASCADE_PROBE_EVERY, CASCADE_WINDOW

    map, features = two_keyframe_scene()
    source = CountingSource([FAR, NEAR])
    failing = FixedSource([FAR])  # the thumbnail finds only the wrong keyframe: its pass never stands
    stage = PriorStage(source, False, fusion=_rerank(map, "pose"), first=failing, first_bar=30, first_min_share=0.34)
    tried = []
    for _ in range(CASCADE_WINDOW + 2 * CASCADE_PROBE_EVERY):
        job = stage.start(GRAY, 2)
        job.wait(None, features)
        tried.append(hasattr(job, "first_pass"))
    assert all(tried[:CASCADE_WINDOW])  # learning: every frame tries it
    after = tried[CASCADE_WINDOW:]
    assert sum(after) == 2 and after[CASCADE_PROBE_EVERY - 1] and after[2 * CASCADE_PROBE_EVERY - 1]  # one frame in 8
    assert source.calls.count(False) == len(after) - 2  # the others: the network's job, as without the cascade
    network = CountingSource([FAR, NEAR])
    standing = PriorStage(network, False, fusion=_rerank(map, "pose"), first=FixedSource([NEAR, FAR]), first_bar=30, first_min_share=1.0)
    for _ in range(CASCADE_WINDOW + CASCADE_PROBE_EVERY):  # it stands every time: every frame keeps trying it
        job = standing.start(GRAY, 2)
        job.wait(None, features)
        assert job.first_pass
    assert network.calls == []


def test_the_share_field_is_validated(tmp_path):
    _refused(tmp_path, "retrieval:\n  cascade_min_share: 1.5\n", "cascade_min_share")
    assert load_profile("default").retrieval.cascade_min_share == pytest.approx(0.34)


def test_a_streams_relocalizations_take_the_first_pass_unless_stream_cascade_is_off():
    from hierloc.localize.localizer import Localizer
    from hierloc.stream.tracking import Tracker

    default = load_profile("default")
    assert default.stream.cascade is True
    for stream, kept in (({}, True), ({"cascade": False}, False)):
        localizer = Localizer(two_keyframe_scene()[0], default.replace(localizer={"prior": "all"}, stream=stream), warm_up=False)
        first = localizer.prior.first = object()  # as a retrieval map's first pass
        Tracker(localizer).close()
        assert (localizer.prior.first is first) == kept


@pytest.mark.parametrize("bar, expected", [(None, 40), (0, 100), (30, 30), (400, 250)])
def test_a_streams_first_pass_stands_at_the_streams_prior_bar(bar, expected):
    """``stream.cascade_prior_min_inliers``: the bar at which a relocalization's first-pass candidates stand (0: the
    retrieval's), never over the pose bar."""
    from hierloc.localize.localizer import Localizer
    from hierloc.stream.tracking import Tracker

    default = load_profile("default")
    assert default.stream.cascade_prior_min_inliers == 40
    stream = {} if bar is None else {"cascade_prior_min_inliers": bar}
    localizer = Localizer(two_keyframe_scene()[0], default.replace(localizer={"prior": "all"}, stream=stream), warm_up=False)
    localizer.prior.first, localizer.prior.first_bar, localizer.prior.prior_bar = object(), 250, 100  # a retrieval map's
    Tracker(localizer).close()
    assert localizer.prior.prior_bar == expected
    without = Localizer(two_keyframe_scene()[0], default.replace(localizer={"prior": "all"}), warm_up=False)
    without.prior.prior_bar = 100
    Tracker(without).close()  # no first pass: nothing to set
    assert without.prior.first is None and without.prior.prior_bar == 100


def test_the_streams_prior_bar_is_validated(tmp_path):
    _refused(tmp_path, "stream:\n  cascade_prior_min_inliers: -1\n", "cascade_prior_min_inliers")


def test_dropping_the_first_pass_gives_back_the_networks_session_made_for_it():
    m = _scene_with_retrieval()
    profile = load_profile("default")
    fusion = make_fusion(m, profile)
    source = RetrievalPrior(m, profile, model=StubModel(16))
    stage = PriorStage(source, False, fusion=fusion, first=make_first_pass(m, profile, source, fusion, governed=False))
    assert isinstance(stage.first, ThumbnailFirst) and source._alone is source.model  # made with the first pass
    stage.drop_first()
    assert stage.first is None and source._alone is None
    assert source.alone() is source.model and source._alone is source.model  # asked for again: made again
    PriorStage(FixedSource([0]), False, fusion=fusion, first=object()).drop_first()  # a source without a session of its own


def test_a_first_pass_between_the_prior_bar_and_the_pose_bar_gives_the_prior_frames_not_the_pose():
    # about 40 verified inliers (NEAR's points): over a prior bar of 30, under a pose bar of 1000
    stage, source, features = _stage(bar=1000)
    stage.prior_bar = 30
    job = stage.start(GRAY, 2)
    np.testing.assert_array_equal(job.wait(None, features), [NEAR, FAR])
    assert source.calls == [] and job.first_pass and job.verified is None  # no network; the place search runs
    stage.prior_bar = 41
    job = stage.start(GRAY, 2)
    job.wait(None, features)
    assert source.calls == [True] and not job.first_pass  # under both bars: the network, alone


def test_the_prior_bar_is_at_most_the_pose_bar():
    stage = PriorStage(FixedSource([0]), False, first_bar=250, prior_bar=300)
    assert stage.prior_bar == 250
    assert PriorStage(FixedSource([0]), False, first_bar=250).prior_bar == 250  # not given: the pose bar's


def _refused(tmp_path, text: str, field: str) -> None:
    path = tmp_path / "p.yaml"
    path.write_text(text)
    with pytest.raises(ProfileError, match=field):
        load_profile(path)


def test_the_prior_bar_field_is_validated_and_reaches_the_localizers_stage(tmp_path):
    from hierloc.localize.localizer import Localizer

    _refused(tmp_path, "retrieval:\n  cascade_prior_min_inliers: 0\n", "cascade_prior_min_inliers")
    assert load_profile("default").retrieval.cascade_prior_min_inliers == 80
    scene = two_keyframe_scene()[0]
    for retrieval, bars in (({}, (250, 80)), ({"cascade_min_inliers": 80}, (80, 80)), ({"cascade_prior_min_inliers": 150}, (250, 150))):
        profile = load_profile("default").replace(localizer={"prior": "all"}, retrieval=retrieval)
        stage = Localizer(scene, profile, warm_up=False).prior
        assert (stage.first_bar, stage.prior_bar) == bars  # the lower bar applies to the prior


def test_inliers_among_counts_the_verified_inliers_a_set_of_keyframes_observes():
    map, features = two_keyframe_scene()
    rerank = _rerank(map, "pose")
    rerank.reorder(np.array([FAR, NEAR]), features, 2)
    verified = dict(rerank.last)
    assert verified["verified"] and verified["inliers"] == 40  # NEAR's 40 true projections
    assert rerank.inliers_among(np.array([NEAR]), verified, features.camera) == 40
    assert rerank.inliers_among(np.array([FAR]), verified, features.camera) == 0  # its matches are no inliers
    assert rerank.inliers_among(np.array([FAR, NEAR]), verified, features.camera) == 40
    assert rerank.inliers_among(np.zeros(0, np.int64), verified, features.camera) == 0
    assert not rerank._among.any()  # the scratch marks are cleared for the next frame's search


def test_frames_the_network_ran_for_count_whether_the_first_pass_would_have_stood():
    from hierloc.localize.priors import CASCADE_WINDOW

    map, features = two_keyframe_scene()
    source = CountingSource([FAR, NEAR])
    stage = PriorStage(source, False, fusion=_rerank(map, "pose"), first=FixedSource([NEAR, FAR]), first_bar=30, first_min_share=0.34)
    stage._first_stood.extend([False] * CASCADE_WINDOW)  # after a stretch where it failed: the network beside the features
    kinds = []
    for _ in range(8):
        job = stage.start(GRAY, 2)
        job.wait(None, features)
        kinds.append("first" if hasattr(job, "first_pass") else "network")
    # each network frame's pose had its 40 inliers among the thumbnail's candidates' points: counted as standing,
    # so after 6 of 16 (>= 0.34) the first pass is tried again, before the one-in-8 probe
    assert kinds == ["network"] * 6 + ["first"] * 2
    assert source.calls == [False] * 6 and list(stage._first_stood)[-8:] == [True] * 8
    failing = PriorStage(
        CountingSource([FAR, NEAR]), False, fusion=_rerank(map, "pose"), first=FixedSource([FAR]), first_bar=30, first_min_share=0.34
    )
    primed = [True] * 5 + [False] * (CASCADE_WINDOW - 5)  # 5 of 16 standing: under 0.34, the network beside
    failing._first_stood.extend(primed)
    failing.start(GRAY, 2).wait(None, features)
    assert sum(failing._first_stood) == 4  # one judged frame in, the oldest out: the thumbnail's keyframe saw no inlier
    unverified = PriorStage(
        CountingSource([FAR, NEAR]), False, fusion=_rerank(map, "pose"), first=FixedSource([NEAR]), first_bar=30, first_min_share=0.34
    )
    unverified._first_stood.extend(primed)
    unverified.start(GRAY, 2).wait(None, None)  # no features: no verified pose to judge by, nothing counted
    assert list(unverified._first_stood) == primed
