"""The frame's own RootSIFT votes for keyframes and their fusion with the network's ranking (issue 32)."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.config import Profile, ProfileError, load_profile
from hierloc.geometry import Camera, pose_matrix
from hierloc.localize.match_index import WordSearch
from hierloc.localize.priors import PriorStage, make_fusion
from hierloc.localize.votes import KeyframeVotes, VoteFusion, fuse_rankings
from hierloc.map import Map


def _unit(index: int, scale: float) -> np.ndarray:
    row = np.zeros(128, np.float32)
    row[index] = scale
    return row


def tiny_map() -> Map:
    """Two words: word 0 holds points 0 and 1 (near 10 e0), word 1 points 2 and 3 (near 100 e2).
    Point 0 is seen by keyframes 0 and 1, point 1 by 2, point 2 by 1 and 2, point 3 by 0."""
    points = np.stack([_unit(0, 10), _unit(0, 10) + _unit(1, 6), _unit(2, 100), _unit(2, 100) + _unit(3, 50)])
    obs_keyframe = [0, 1, 2, 1, 2, 0]
    obs_point = [0, 0, 1, 2, 2, 3]
    return Map.from_observations(
        keyframe_names=[f"k{k}.png" for k in range(3)],
        cameras=[Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))],
        keyframe_camera=np.zeros(3, np.int32),
        keyframe_world_from_camera=np.stack([pose_matrix(np.eye(3), [0.1 * k, 0, 0]) for k in range(3)]),
        points_xyz=np.array([[0, 0, 5.0]] * 4),
        points_descriptor=points.astype(np.uint8),
        obs_keyframe=np.array(obs_keyframe),
        obs_point=np.array(obs_point),
        obs_xy=np.full((6, 2), 100.0),
        descriptor="rootsift",
        match_words=np.stack([_unit(0, 10), _unit(2, 100)]),
        points_word=np.array([0, 0, 1, 1], np.int32),
    )


def test_votes_on_a_known_map():
    votes = KeyframeVotes(tiny_map(), ratio=0.8)
    halfway = _unit(0, 10) + _unit(1, 3)  # as near point 0 as point 1: fails the ratio test
    query = np.stack([_unit(0, 10), _unit(2, 100), _unit(2, 99), halfway]).astype(np.uint8)
    assert sorted(votes.matched_points(query).tolist()) == [0, 2, 2]
    np.testing.assert_array_equal(votes.scores(query), [1.0, 3.0, 2.0])
    np.testing.assert_array_equal(votes.rank(query, 10), [1, 2, 0])
    np.testing.assert_array_equal(votes.rank(query, 2), [1, 2])
    only_point_3 = (_unit(2, 100) + _unit(3, 50))[None].astype(np.uint8)
    np.testing.assert_array_equal(votes.rank(only_point_3, 10), [0])  # keyframes without votes left out


def test_votes_keep_the_stored_descriptors_and_widen_only_the_candidates_rows():
    # a float32 copy of every point was 512 MB at 10,000 keyframes: the rows stay uint8, a search
    # among some points widens theirs, exactly (the same matches as the float32 copy gave)
    map = tiny_map()
    votes = KeyframeVotes(map, ratio=0.8)
    assert votes.stored.dtype == np.uint8 and votes.stored.shape == (4, 128)
    query = np.stack([_unit(0, 10), _unit(2, 100), _unit(2, 99), _unit(2, 100) + _unit(3, 50)]).astype(np.uint8)
    keypoints, points = votes.matches(query, among=np.array([2, 3]))
    np.testing.assert_array_equal(keypoints, [1, 2, 3])
    np.testing.assert_array_equal(points, [2, 2, 3])
    assert votes._everything is None  # a candidates' search never widened the whole map
    keypoints, points = votes.matches(query, among=np.array([0, 1, 2, 3]))
    np.testing.assert_array_equal(points, [0, 2, 2, 3])
    np.testing.assert_array_equal(votes.matches(query)[1], points)  # the whole map: the same matches
    assert votes._everything is not None and votes._everything.dtype == np.float32
    empty = votes.matches(query, among=np.zeros(0, np.int64))
    assert len(empty[0]) == 0 and len(empty[1]) == 0


def test_the_word_search_reads_uint8_rows_as_their_float32_widening():
    # the re-rank hands the kernel the candidates' rows as stored (uint8), not widened to float32 first:
    # every distance, neighbour and per-point minimum is the float32 copy's, bit for bit
    rng = np.random.default_rng(3)
    words, dim = 6, 128
    place = rng.integers(0, 256, (300, dim), dtype=np.uint8)
    word_start = np.searchsorted(np.sort(rng.integers(0, words, len(place))), np.arange(words + 1)).astype(np.int64)
    query = rng.integers(0, 256, (37, dim)).astype(np.float32)
    query_words = np.stack([rng.permutation(words)[:2] for _ in range(len(query))]).astype(np.int32)
    outputs = []
    for rows in (place, place.astype(np.float32)):
        best1, best2 = np.empty(len(query), np.float32), np.empty(len(query), np.float32)
        index1, column_min = np.empty(len(query), np.int32), np.empty(len(place), np.float32)
        WordSearch(words)(query, query_words, rows, word_start, best1, best2, index1, column_min)
        outputs.append((best1, best2, index1, column_min))
    for uint8_out, float_out in zip(*outputs):
        np.testing.assert_array_equal(uint8_out, float_out)
    assert (outputs[0][2] >= 0).all()  # every query found a neighbour (no empty case hiding a difference)
    # and the votes' candidates search widens nothing: the gathered rows go to the kernel as they are
    votes = KeyframeVotes(tiny_map(), ratio=0.8)
    votes.matches(np.stack([_unit(0, 10), _unit(2, 100)]).astype(np.uint8), among=np.array([2, 3]))
    assert len(votes._widened) == 0 and len(votes._gathered) >= 2


def test_votes_without_query_features_or_vocabulary():
    votes = KeyframeVotes(tiny_map())
    empty = np.zeros((0, 128), np.uint8)
    np.testing.assert_array_equal(votes.scores(empty), [0.0, 0.0, 0.0])
    assert votes.rank(empty, 10).dtype == np.int32 and len(votes.rank(empty, 10)) == 0
    no_words = tiny_map()
    del no_words.arrays["match_words"], no_words.arrays["points_word"]
    with pytest.raises(ValueError, match="match_words"):
        KeyframeVotes(no_words)
    profile = Profile().replace(retrieval={"fusion": "votes"})
    assert make_fusion(no_words, profile) is None  # off, logged: the map cannot vote


def test_reciprocal_rank_fusion_order():
    network, votes = [5, 3, 1], [1, 7]
    # k = 10: 1 -> .5/13 + .5/11, 5 -> .5/11, 3 and 7 -> .5/12 (tie: the network's first)
    np.testing.assert_array_equal(fuse_rankings(network, votes, 0.5, 10), [1, 5, 3, 7])
    np.testing.assert_array_equal(fuse_rankings(network, votes, 0.0, 10), [5, 3, 1, 7])
    np.testing.assert_array_equal(fuse_rankings(network, votes, 1.0, 10), [1, 7, 5, 3])
    np.testing.assert_array_equal(fuse_rankings(network, votes, 0.5, 2), [1, 5])
    np.testing.assert_array_equal(fuse_rankings(network, [], 0.5, 10), [5, 3, 1])
    assert len(fuse_rankings([], [], 0.5, 10)) == 0


def test_fusion_profile_fields_are_validated(tmp_path):
    profile = Profile().replace(retrieval={"rerank": "none"})  # the default's geometric re-ranking off: the fusion alone
    assert profile.retrieval.fusion == "none" and make_fusion(tiny_map(), profile) is None
    for text, field in (("fusion: bag", "fusion"), ("fusion_weight: 1.5", "fusion_weight"), ("fusion_candidates: 0", "fusion_candidates")):
        path = tmp_path / "p.yaml"
        path.write_text(f"retrieval:\n  {text}\n")
        with pytest.raises(ProfileError, match=field):
            load_profile(path)
    path.write_text("retrieval:\n  fusion: votes\n  fusion_weight: 0.25\n  rerank: none\n")
    fusion = make_fusion(tiny_map(), load_profile(path))
    assert isinstance(fusion, VoteFusion) and fusion.weight == 0.25 and fusion.candidates == 50
    oracle = load_profile(path).replace(localizer={"prior": "oracle"})
    assert make_fusion(tiny_map(), oracle) is None  # no network ranking to fuse


class FixedSource:
    def __init__(self, ranking):
        self.ranking = np.asarray(ranking, np.int32)
        self.asked = []

    def prior_frames(self, image_gray, num):
        self.asked.append(num)
        return self.ranking[:num]


class Features:
    def __init__(self, descriptors):
        self.descriptors = descriptors

    def __len__(self):
        return len(self.descriptors)


@pytest.mark.parametrize("concurrent", [False, True])
def test_prior_stage_fuses_once_features_exist(concurrent):
    fusion = VoteFusion(tiny_map(), weight=1.0, candidates=3)
    source = FixedSource([0, 2, 1])
    stage = PriorStage(source, concurrent, fusion=fusion)
    try:
        gray = np.zeros((8, 8), np.uint8)
        query = np.stack([_unit(0, 10), _unit(2, 100), _unit(2, 99)]).astype(np.uint8)
        np.testing.assert_array_equal(stage.start(gray, 2).wait(None, Features(query)), [1, 2])  # the votes' order
        assert source.asked[-1] == 3  # the fusion's candidates, not N
        np.testing.assert_array_equal(stage.start(gray, 2).wait(None, None), [0, 2])  # no features: the network's
        np.testing.assert_array_equal(stage.start(gray, 2, given=np.array([2], np.int32)).wait(None, Features(query)), [2])
    finally:
        stage.close()


def test_localizer_with_fusion_on_a_small_map(templering_map, dataset):
    from hierloc.formats.queries import load_dataset_queries
    from hierloc.localize.localizer import Localizer

    map = Map.load(templering_map)
    assert map.has("match_words")
    name, camera = load_dataset_queries(dataset("templering"))[0]
    image = dataset("templering") / "images" / name
    reversed_ranking = FixedSource(np.arange(map.num_keyframes)[::-1])  # a poor network: the wrong end first
    # the fusion alone: the default's geometric re-ranking and diverse selection off
    plain_prior = {"prior_candidates": 0, "prior_min_new_points": 0.0}
    profile = load_profile("default").replace(
        retrieval={"fusion": "votes", "fusion_weight": 1.0, "num_prior_frames": 5, "rerank": "none"}, localizer=plain_prior
    )
    localizer = Localizer(map, profile, prior_source=reversed_ranking)
    try:
        result = localizer.localize(image, camera)
        features = localizer.extractor(_gray(image), camera)
        voted = localizer.prior.fusion.votes.rank(features.descriptors, 5)
        assert result.success
        assert len(voted) and int(voted[0]) in result.prior_frames.tolist()
        assert result.timings["global_search"] > 0.0  # the votes and the fusion are the frame's search
    finally:
        localizer.close()
    plain_profile = load_profile("default").replace(retrieval={"num_prior_frames": 5, "rerank": "none"}, localizer=plain_prior)
    plain = Localizer(map, plain_profile, prior_source=reversed_ranking)
    try:
        assert plain.prior.fusion is None
        np.testing.assert_array_equal(plain.localize(image, camera).prior_frames, np.arange(map.num_keyframes)[::-1][:5])
    finally:
        plain.close()


def _gray(path):
    from hierloc.images import read_image

    return read_image(path)


def test_bench_reports_votes_and_each_network_fused(templering_map, dataset):
    from hierloc.bench.retrieval import _measures, hierloc_map_and_queries, votes_entries

    spec = hierloc_map_and_queries(dataset("templering"), templering_map)
    count = spec["map"].num_keyframes
    reversed_ranking = [np.arange(count)[::-1][:50] for _ in spec["queries"]]
    entries = votes_entries(spec, {"fake": reversed_ranking}, [0.0, 1.0])
    assert set(entries) == {"votes", "fake+votes@0", "fake+votes@1"}
    assert entries["fake+votes@0"]["place_recall"] == _measures(spec, reversed_ranking)["place_recall"]  # weight 0: the network's
    assert entries["fake+votes@1"]["place_recall"]["10"] == entries["votes"]["place_recall"]["10"]
    assert entries["votes"]["place_recall"]["10"] >= 0.8  # a small scene: the keypoints find it
    assert entries["votes"]["median_votes_ms"] > 0


def test_a_stream_tracks_with_the_fused_prior(dataset, tmp_path):
    """tum_rpy's first 48 frames (12 keyframes) as a stream with ``retrieval.fusion: votes``: the
    relocalizations (prior_used retrieval, fused) and the tracked frames localize."""
    import json

    from hierloc.build.builder import build_map
    from hierloc.formats.dataset import load_dataset
    from hierloc.stream.replay import replay

    root = dataset("tum_rpy")
    images, queries, gt = load_dataset(root)
    chosen = images[:48:4]
    built, _ = build_map(chosen, load_profile("default"), progress=False, retrieval=True)
    inside = sorted((n, c) for n, _, c in queries if chosen[0].name < n < chosen[-1].name)
    profile = load_profile("default").replace(retrieval={"fusion": "votes", "fusion_weight": 0.3})
    from hierloc.localize.localizer import Localizer

    localizer = Localizer(built, profile)
    assert localizer.prior.fusion is not None
    out = tmp_path / "stream.jsonl"
    try:
        replay(built, root / "images", out, queries=inside, gt=gt, progress=False, stream=True, localizer=localizer)
    finally:
        localizer.close()
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert {r["prior_used"] for r in records} >= {"retrieval", "tracking"}
    good = [r for r in records if r["success"] and r["position_error_m"] <= 0.1]
    assert len(good) >= 0.8 * len(records)
