"""Geometric re-ranking of the network's candidates with the frame's own matches (issue 32,
``retrieval.rerank``, :class:`hierloc.localize.votes.GeometricRerank`)."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.config import Profile, ProfileError, load_profile
from hierloc.features.base import Features
from hierloc.geometry import Camera, invert_pose, pose_matrix, project, rank_views_by_pose
from hierloc.localize.pose import refine_pose
from hierloc.localize.priors import PriorStage, ReorderChain, make_fusion, oracle_prior_frames, verified_rerank
from hierloc.localize.votes import GeometricRerank, VoteFusion
from hierloc.map import Map

CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
NEAR, FAR = 0, 1  # keyframe 0 beside the query; keyframe 1 five metres off


def two_keyframe_scene(seed: int = 0, consistent: int = 40, inconsistent: int = 50):
    """A query at the origin looking along +z. Keyframe NEAR (10 cm away) observes ``consistent``
    points whose query keypoints are their true projections; keyframe FAR (5 m away, same
    direction) observes ``inconsistent`` points, more of them, matched to keypoints at random
    pixels: more raw matches, no geometry. Every point has its own descriptor, and the query's
    descriptors are the points' own (each keypoint matches its point)."""
    rng = np.random.default_rng(seed)
    count = consistent + inconsistent
    xyz = np.column_stack([rng.uniform(-2, 2, count), rng.uniform(-1.5, 1.5, count), rng.uniform(4, 8, count)])
    descriptors = rng.integers(0, 256, (count, 128)).astype(np.uint8)
    query_pose = np.eye(4)
    pixels, _ = project(invert_pose(query_pose), CAMERA.K, xyz)
    pixels[consistent:] = np.column_stack([rng.uniform(0, 640, inconsistent), rng.uniform(0, 480, inconsistent)])
    obs_keyframe = np.array([NEAR] * consistent + [FAR] * inconsistent)
    map = Map.from_observations(
        keyframe_names=["near.png", "far.png"],
        cameras=[CAMERA],
        keyframe_camera=np.zeros(2, np.int32),
        keyframe_world_from_camera=np.stack([pose_matrix(np.eye(3), [0.1, 0, 0]), pose_matrix(np.eye(3), [5.0, 0, 0])]),
        points_xyz=xyz,
        points_descriptor=descriptors,
        obs_keyframe=obs_keyframe,
        obs_point=np.arange(count),
        obs_xy=np.full((count, 2), 100.0),
        descriptor="rootsift",
        match_words=descriptors[:1].astype(np.float32),  # one word: every point compared
        points_word=np.zeros(count, np.int32),
    )
    features = Features(pixels, descriptors, np.ones(count, np.float32), CAMERA, 1.0)
    return map, features


def _rerank(map, mode: str, candidates: int = 50) -> GeometricRerank:
    return GeometricRerank(map, mode, candidates, ratio=0.8, iterations=300, threshold_px=8.0, min_inliers=12)


@pytest.mark.parametrize("mode", ["pose", "inliers"])
def test_verified_geometry_moves_ahead_of_more_raw_matches(mode):
    map, features = two_keyframe_scene()
    rerank = _rerank(map, mode)
    keypoints, _, rows, candidate = rerank.correspondences(np.array([FAR, NEAR]), features)
    assert np.bincount(candidate).tolist() == [50, 40]  # the far keyframe has more raw matches
    np.testing.assert_array_equal(rerank.reorder(np.array([FAR, NEAR]), features, 10), [NEAR, FAR])
    assert rerank.last["verified"] and rerank.last["inliers"] >= 40
    np.testing.assert_array_equal(rerank.reorder(np.array([NEAR, FAR]), features, 1), [NEAR])


def test_unverified_geometry_keeps_the_network_order():
    map, features = two_keyframe_scene(consistent=5, inconsistent=50)  # 5 consistent: under min_inliers
    for mode in ("pose", "inliers"):
        rerank = _rerank(map, mode)
        np.testing.assert_array_equal(rerank.reorder(np.array([FAR, NEAR]), features, 10), [FAR, NEAR])
        assert not rerank.last["verified"]


def test_only_the_candidates_are_reordered():
    map, features = two_keyframe_scene()
    rerank = _rerank(map, "pose", candidates=1)  # only FAR is a candidate: NEAR's matches are not used
    np.testing.assert_array_equal(rerank.reorder(np.array([FAR, NEAR]), features, 10), [FAR, NEAR])
    assert rerank.last["matches"] == 50


def test_empty_input():
    map, features = two_keyframe_scene()
    none = Features(np.zeros((0, 2)), np.zeros((0, 128), np.uint8), np.zeros(0, np.float32), CAMERA, 1.0)
    for mode in ("pose", "inliers"):
        rerank = _rerank(map, mode)
        out = rerank.reorder(np.array([FAR, NEAR]), none, 10)
        assert out.dtype == np.int32
        np.testing.assert_array_equal(out, [FAR, NEAR])  # no keypoints: the network's order
        np.testing.assert_array_equal(rerank.reorder(np.array([FAR, NEAR]), None, 10), [FAR, NEAR])
        assert len(rerank.reorder(np.zeros(0, np.int32), features, 10)) == 0  # no candidates
    with pytest.raises(ValueError, match="rerank"):
        GeometricRerank(map, "votes", 50, 0.8, 300, 8.0, 12)


def test_rank_views_by_pose_is_the_oracles_rule():
    map, _ = two_keyframe_scene()
    away = pose_matrix(np.diag([-1.0, 1.0, -1.0]), [0.0, 0, 0])  # facing the other way: last
    poses = np.stack([np.asarray(map.keyframe_world_from_camera)[FAR], away, np.asarray(map.keyframe_world_from_camera)[NEAR]])
    np.testing.assert_array_equal(rank_views_by_pose(poses, np.eye(4)), [2, 0, 1])
    np.testing.assert_array_equal(oracle_prior_frames(map, np.eye(4), 2), [NEAR, FAR])


def test_rerank_profile_fields_are_validated(tmp_path):
    map, _ = two_keyframe_scene()
    assert Profile().retrieval.rerank == "pose" and isinstance(make_fusion(map, Profile()), GeometricRerank)  # the default
    assert make_fusion(map, Profile().replace(retrieval={"rerank": "none"})) is None
    assert load_profile("paper").retrieval.rerank == "none"  # the paper's pipeline: the network's order
    path = tmp_path / "p.yaml"
    for text, field in (
        ("rerank: geometric", "rerank"),
        ("rerank_candidates: 0", "rerank_candidates"),
        ("rerank_iterations: 0", "rerank_iterations"),
    ):
        path.write_text(f"retrieval:\n  {text}\n")
        with pytest.raises(ProfileError, match=field):
            load_profile(path)
    path.write_text("retrieval:\n  rerank: inliers\n  rerank_candidates: 20\n")
    rerank = make_fusion(map, load_profile(path))
    assert isinstance(rerank, GeometricRerank) and rerank.mode == "inliers" and rerank.candidates == 20
    assert rerank.threshold_px == Profile().pose.reprojection_error_px and rerank.min_inliers == Profile().pose.min_inliers
    both = make_fusion(map, load_profile(path).replace(retrieval={"fusion": "votes"}))
    assert isinstance(both, ReorderChain) and isinstance(both.steps[0], VoteFusion) and both.steps[-1] is not None
    assert both.candidates == 50  # the fusion's 50: the rerank then sees them
    assert make_fusion(map, load_profile(path).replace(localizer={"prior": "oracle"})) is None
    assert make_fusion(map, load_profile(path), descriptor_dim=64) is None  # a baseline's FREAK: not the vocabulary's
    assert make_fusion(map, load_profile(path), descriptor_dim=128) is not None


class FixedSource:
    def __init__(self, ranking):
        self.ranking = np.asarray(ranking, np.int32)

    def prior_frames(self, image_gray, num):
        return self.ranking[:num]


@pytest.mark.parametrize("concurrent", [False, True])
def test_prior_stage_reranks_once_features_exist(concurrent):
    map, features = two_keyframe_scene()
    stage = PriorStage(FixedSource([FAR, NEAR]), concurrent, fusion=_rerank(map, "pose"))
    try:
        gray = np.zeros((8, 8), np.uint8)
        np.testing.assert_array_equal(stage.start(gray, 2).wait(None, features), [NEAR, FAR])
        np.testing.assert_array_equal(stage.start(gray, 2).wait(None, None), [FAR, NEAR])  # no features yet: the network's
    finally:
        stage.close()


def test_the_option_changes_the_localizers_prior_frames(templering_map, dataset):
    """templering with a poor network (keyframes in reverse order): ``rerank: pose`` brings the
    keyframes nearest the query's true pose among the candidates first, and is timed in the frame's
    global_search; ``none`` keeps the network's frames."""
    from hierloc.formats.queries import load_dataset_queries, load_queries_gt
    from hierloc.localize.localizer import Localizer

    map = Map.load(templering_map)
    name, camera = load_dataset_queries(dataset("templering"))[0]
    truth = load_queries_gt(dataset("templering") / "queries_gt.txt")[name]
    image = dataset("templering") / "images" / name
    reversed_ranking = FixedSource(np.arange(map.num_keyframes)[::-1])
    runs = {}
    for mode in ("none", "pose"):
        # the localizer's diverse selection off: the prior frames are the (re-ranked) ranking's first 5
        profile = load_profile("default").replace(
            retrieval={"rerank": mode, "num_prior_frames": 5}, localizer={"prior_candidates": 0, "prior_min_new_points": 0.0}
        )
        localizer = Localizer(map, profile, prior_source=reversed_ranking)
        try:
            runs[mode] = localizer.localize(image, camera)
        finally:
            localizer.close()
    np.testing.assert_array_equal(runs["none"].prior_frames, np.arange(map.num_keyframes)[::-1][:5])
    assert runs["pose"].success
    assert runs["pose"].prior_frames.tolist() != runs["none"].prior_frames.tolist()
    oracle = oracle_prior_frames(map, truth, 5).tolist()
    assert int(runs["pose"].prior_frames[0]) in oracle  # the verified pose found the query's neighbours
    assert runs["pose"].timings["global_search"] > runs["none"].timings["global_search"]


def test_the_place_matchings_words_are_assigned_once_and_change_nothing(templering_map, dataset):
    """The localizer's re-rank takes the frame's words from the place matching's WordIndex (its
    8 nearest, the first 2 of them): the same matches as its own assignment, and one product of
    the keypoints with the vocabulary for the frame (the matching finds them assigned)."""
    from hierloc.formats.queries import load_dataset_queries
    from hierloc.images import read_image
    from hierloc.localize.localizer import Localizer
    from hierloc.localize.match_index import WordIndex

    map = Map.load(templering_map)
    name, camera = load_dataset_queries(dataset("templering"))[0]
    localizer = Localizer(map, load_profile("default"), prior_source=FixedSource(np.arange(map.num_keyframes)))
    try:
        index, rerank = localizer.matcher.index, localizer.prior.fusion
        assert isinstance(index, WordIndex) and rerank.word_index is index
        features = localizer.extractor(read_image(dataset("templering") / "images" / name), camera)
        among = np.arange(0, map.num_points, 3)
        alone = rerank.votes.matches(features.descriptors, among)
        shared = rerank.votes.matches(features.descriptors, among, index)
        assert len(alone[0]) > 50
        for mine, theirs in zip(alone, shared):
            np.testing.assert_array_equal(mine, theirs)
        products = []
        original = np.matmul

        def counting(a, b, *args, **kwargs):
            if getattr(b, "shape", None) == index.words.T.shape:
                products.append(a.shape)
            return original(a, b, *args, **kwargs)

        index._assigned_count = -1  # forget the frame above
        np.matmul = counting
        try:
            assert localizer.localize(read_image(dataset("templering") / "images" / name), camera).success
        finally:
            np.matmul = original
        # the re-rank's (in two halves on two cores: hierloc.threads.second_core); the place matching
        # found the words assigned: every keypoint's row once
        assert sum(shape[0] for shape in products) == len(features) and 1 <= len(products) <= 2
    finally:
        localizer.close()
    # a vocabulary of another size is not shared
    other = WordIndex(np.zeros((3, 128), np.float32), np.zeros(1, np.int32), 8, 10, 10)
    assert not rerank.votes.shares_words(other)


def test_matches_among_a_subset_of_points():
    map, features = two_keyframe_scene()
    votes = GeometricRerank(map, "pose", 50, 0.8, 300, 8.0, 12).votes
    keypoints, points = votes.matches(features.descriptors)
    np.testing.assert_array_equal(points, keypoints)  # each keypoint its own point
    among = np.arange(40, 90)  # the far keyframe's points only
    keypoints, points = votes.matches(features.descriptors, among)
    np.testing.assert_array_equal(points, np.arange(40, 90))
    np.testing.assert_array_equal(keypoints, np.arange(40, 90))
    assert len(votes.matches(features.descriptors, np.zeros(0, np.int64))[0]) == 0


@pytest.mark.slow
def test_bench_reports_each_network_reranked(templering_map, dataset):
    from hierloc.bench.retrieval import _measures, hierloc_map_and_queries, rerank_entries

    spec = hierloc_map_and_queries(dataset("templering"), templering_map)
    assert all(camera is not None for camera in spec["cameras"])
    count = spec["map"].num_keyframes
    reversed_ranking = [np.arange(count)[::-1][:50] for _ in spec["queries"]]
    entries = rerank_entries(spec, {"fake": reversed_ranking}, ["pose"], load_profile("default"))
    assert set(entries) == {"fake+rerank:pose"}
    entry = entries["fake+rerank:pose"]
    assert entry["prior_recall"]["10"] >= _measures(spec, reversed_ranking)["prior_recall"]["10"]
    assert entry["place_recall"]["10"] >= 0.8  # a small scene: the pose finds it
    assert entry["prior_frames"]["place_recall"]["10"] is not None and entry["median_rerank_ms"] > 0
    no_cameras = {**spec, "cameras": [None] * len(spec["queries"])}
    assert rerank_entries(no_cameras, {"fake": reversed_ranking}, ["pose"]) == {}  # no intrinsics: skipped


def test_pose_mode_takes_every_correspondence_of_the_candidates():
    """The pose mode's matches (no observers) are exactly the rows the correspondences give:
    every match is a point a candidate observes; the candidates' points come each once, in the order first seen."""
    map, features = two_keyframe_scene()
    rerank = _rerank(map, "pose")
    top = np.array([FAR, NEAR])
    keypoints, points, rows, _ = rerank.correspondences(top, features)
    fast_keypoints, fast_points = rerank.votes.matches(features.descriptors, rerank._candidate_points(top))
    np.testing.assert_array_equal(np.unique(rows), np.arange(len(points)))  # every match is a candidate's point
    np.testing.assert_array_equal(fast_keypoints, keypoints)
    np.testing.assert_array_equal(fast_points, points)
    np.testing.assert_array_equal(rerank._candidate_points(np.array([NEAR, NEAR])), np.arange(40))
    both = rerank._candidate_points(top)  # FAR's points first, then NEAR's not seen yet: the marks, not a sort
    observed = np.concatenate([map.keyframe_points(k) for k in top])
    _, first = np.unique(observed, return_index=True)
    np.testing.assert_array_equal(both, observed[np.sort(first)])
    assert not rerank._among.any() and len(rerank._candidate_points(np.zeros(0, np.int64))) == 0


# The re-rank's verified pose as the frame's (``localizer.rerank_pose_min_inliers``): refined on the re-rank's own
# matches instead of a place search when it then holds the bar; the place search otherwise.
def test_a_verified_rerank_keeps_its_pose_and_matches():
    map, features = two_keyframe_scene(consistent=40, inconsistent=50)
    rerank = _rerank(map, "pose")
    rerank.reorder(np.array([FAR, NEAR]), features, 2)
    last = verified_rerank(rerank)
    assert last is not None and last["verified"]
    # the 40 consistent points (the first 40) are among the matches, at their own keypoints
    ids = np.asarray(last["point_ids"])
    assert len(ids) == len(last["points_2d"]) == 90 and set(range(40)) <= set(ids.tolist())
    np.testing.assert_array_equal(last["points_2d"], features.keypoints[ids])  # keypoint i is point i's
    np.testing.assert_allclose(last["world_from_camera"][:3, 3], [0.0, 0.0, 0.0], atol=1e-6)  # the query is at the origin
    assert verified_rerank(ReorderChain([rerank])) is last


def test_an_unverified_or_absent_rerank_gives_none():
    map, features = two_keyframe_scene(consistent=5, inconsistent=50)  # too few consistent points to verify
    rerank = _rerank(map, "pose")
    rerank.reorder(np.array([FAR, NEAR]), features, 2)
    assert verified_rerank(rerank) is None
    assert verified_rerank(None) is None
    empty = _rerank(map, "pose")
    no_keypoints = Features(np.zeros((0, 2)), np.zeros((0, 128), np.uint8), np.zeros(0, np.float32), CAMERA, 1.0)
    np.testing.assert_array_equal(empty.reorder(np.array([FAR, NEAR]), no_keypoints, 2), [FAR, NEAR])
    assert verified_rerank(empty) is None


@pytest.mark.parametrize("concurrent", [False, True])
def test_each_job_carries_its_own_frames_verified_pose(concurrent):
    """A job sees the re-rank of its own frame only: none without features, none for a given prior, even right
    after a frame that verified one."""
    map, features = two_keyframe_scene()
    stage = PriorStage(FixedSource([FAR, NEAR]), concurrent, fusion=_rerank(map, "pose"))
    gray = np.zeros((8, 8), np.uint8)
    try:
        job = stage.start(gray, 2)
        job.wait(None, features)
        assert job.verified is not None and job.verified["verified"]
        given = stage.start(gray, 2, given=np.array([NEAR], np.int32))
        given.wait(None, features)
        assert given.verified is None
        bare = stage.start(gray, 2)
        bare.wait(None, None)
        assert bare.verified is None
    finally:
        stage.close()


def _localize(map, image, camera, bar: int, monkeypatch=None):
    from hierloc.localize.localizer import Localizer

    profile = load_profile("default").replace(localizer={"rerank_pose_min_inliers": bar})
    localizer = Localizer(map, profile, prior_source=FixedSource(np.arange(map.num_keyframes)))  # the fixture has no network
    try:
        if monkeypatch is not None:  # the place search must not run, nor any place be formed
            monkeypatch.setattr(localizer.search, "run", lambda *a, **k: pytest.fail("the place search ran"))
            monkeypatch.setattr(localizer, "clusterer", lambda *a, **k: pytest.fail("places were formed"))
        front = localizer.front(image, camera)
        return localizer.finish(front, localizer.search_places(front)), front
    finally:
        localizer.close()


def test_the_frames_pose_is_the_reranks_refined_without_a_place_search(templering_map, dataset, monkeypatch):
    from hierloc.formats.queries import load_dataset_queries, load_queries_gt
    from hierloc.geometry import pose_error
    from hierloc.map import Map

    map = Map.load(templering_map)
    name, camera = load_dataset_queries(dataset("templering"))[0]
    truth = load_queries_gt(dataset("templering") / "queries_gt.txt")[name]
    image = dataset("templering") / "images" / name
    placed, _ = _localize(map, image, camera, 0)
    assert placed.success and placed.path == "places"
    result, front = _localize(map, image, camera, 12, monkeypatch)
    assert result.success and result.path == "rerank" and result.places_found == 0 and front.places == []
    verified = front.verified
    points_3d = np.asarray(map.points_xyz, np.float64)[verified["point_ids"]]
    expected = refine_pose(
        verified["points_2d"], points_3d, front.features.camera, load_profile("default").pose, invert_pose(verified["world_from_camera"])
    )
    np.testing.assert_array_equal(result.world_from_camera, expected.world_from_camera)  # exactly that refinement
    assert result.num_inliers == expected.num_inliers and result.num_matches == len(verified["point_ids"])
    np.testing.assert_array_equal(result.inlier_point_ids, np.asarray(verified["point_ids"])[expected.inliers])
    np.testing.assert_array_equal(result.place_frames, front.prior)
    assert pose_error(result.world_from_camera, truth)[0] < 0.01  # templering's scale: centimetres are a lot
    # a bar over what the refined pose holds: the place search, as with the option off
    higher, _ = _localize(map, image, camera, expected.num_inliers + 1)
    assert higher.path == "places" and np.array_equal(higher.world_from_camera, placed.world_from_camera)


def test_the_bar_is_validated(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("localizer:\n  rerank_pose_min_inliers: -1\n")
    with pytest.raises(ProfileError, match="rerank_pose_min_inliers"):
        load_profile(path)
    assert load_profile("default").localizer.rerank_pose_min_inliers == 200
