"""The query-adaptive fusion of the network and the thumbnail (issue 32, ``retrieval.thumbnail_fusion:
adaptive``): each source's scores standardised over the map, weighed per query by how far its best
stands out against how far it stands out on the map's own keyframes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers import StubModel, map_with_descriptors

from hierloc.config import ProfileError, RetrievalConfig, load_profile
from hierloc.localize.retrieval import RetrievalPrior, project, with_thumbnail_arrays
from hierloc.localize.thumbnail import (
    AdaptiveIndex,
    adaptive_weights,
    source_reference,
    standardised,
    thumbnail_descriptor,
)


def _z(row):
    row = np.asarray(row, np.float64)
    return standardised(row, np.array([row.mean()]), np.array([row.std()]))


def adaptive_scores(network: np.ndarray, thumb: np.ndarray, references=(1.0, 1.0), power: float = 4.0) -> np.ndarray:
    """The fusion written out over every keyframe, what the index is checked against: the two similarity
    matrices (Q x K each, or K) standardised per query, weighted by each source's share (Q x K out)."""
    network, thumb = np.atleast_2d(np.asarray(network, np.float64)), np.atleast_2d(np.asarray(thumb, np.float64))
    if network.shape != thumb.shape:
        raise ValueError(f"adaptive fusion: the network's scores are {network.shape}, the thumbnail's {thumb.shape}")
    network_z = standardised(network, network.mean(axis=1), network.std(axis=1))
    thumb_z = standardised(thumb, thumb.mean(axis=1), thumb.std(axis=1))
    share_n, share_t = adaptive_weights(network_z, thumb_z, references, power)
    return (share_n[:, None] * network_z + share_t[:, None] * thumb_z).astype(np.float32)


def test_an_l_shaped_curve_gets_more_weight_than_a_flat_one_exactly():
    l_shaped = [1.0, 0.0, 0.0, 0.0, 0.0]  # mean 0.2, deviation 0.4: best z 2
    flat = [0.6, 0.4, 0.6, 0.4, 0.5]  # mean 0.5, deviation sqrt(0.008): best z 1.118
    assert np.isclose(_z(l_shaped).max(), 2.0)
    best_flat = 0.1 / np.sqrt(0.008)
    share_n, share_t = adaptive_weights(_z(l_shaped), _z(flat), references=(1.0, 1.0), power=4.0)
    assert np.isclose(share_n[0], 2.0**4 / (2.0**4 + best_flat**4)) and np.isclose(share_n[0] + share_t[0], 1.0)
    assert share_n[0] > 0.9
    # the other way round, and each source's reference divides its best z: a thumbnail whose best is
    # only what it reaches on the map's own keyframes (reference 2) is no surer than a flat curve there
    share_n, share_t = adaptive_weights(_z(flat), _z(l_shaped), references=(best_flat, 2.0), power=4.0)
    assert np.isclose(share_t[0], 0.5)
    share_n, _ = adaptive_weights(_z(l_shaped), _z(flat), references=(1.0, 1.0), power=0.0)
    assert np.isclose(share_n[0], 0.5)  # power 0: equal shares
    # nothing stands out (a single keyframe, equal scores): equal shares, no division by zero
    share_n, share_t = adaptive_weights(_z([0.3]), _z([0.7]))
    assert share_n[0] == share_t[0] == 0.5


def test_the_fused_ranking_on_a_known_case():
    # the network is confused (flat, its best keyframe 1), the thumbnail sure of keyframe 3
    network = np.array([[0.50, 0.52, 0.49, 0.51, 0.50, 0.48]])
    thumb = np.array([[0.10, 0.12, 0.11, 0.90, 0.10, 0.13]])
    fused = adaptive_scores(network, thumb, power=4.0)
    assert int(np.argmax(fused[0])) == 3
    # ... and where the thumbnail is the confused one, the network's best wins
    sure_network = np.array([[0.1, 0.1, 0.9, 0.1, 0.1, 0.1]])
    fused = adaptive_scores(sure_network, network)
    assert int(np.argmax(fused[0])) == 2
    # with equal shares (power 0) the standardised sum: the flat network's own best (1) is outvoted too
    assert int(np.argmax(adaptive_scores(network, thumb, power=0.0)[0])) == 3
    # per query, a weighted sum of the two cosines plus a constant: the shares as computed apart
    z_n, z_t = _z(network[0]), _z(thumb[0])
    share_n, share_t = adaptive_weights(z_n, z_t, power=4.0)
    assert np.allclose(adaptive_scores(network, thumb, power=4.0), share_n[0] * z_n + share_t[0] * z_t, atol=1e-6)
    with pytest.raises(ValueError, match="network's scores are"):
        adaptive_scores(network, thumb[:, :4])


def test_source_reference_is_each_keyframes_best_z_against_the_others():
    rng = np.random.default_rng(0)
    database = rng.standard_normal((12, 5)).astype(np.float32)
    database /= np.linalg.norm(database, axis=1, keepdims=True)
    best = []
    for k in range(12):  # the same thing written out: each keyframe against the 11 others
        others = np.delete(database @ database[k], k).astype(np.float64)
        best.append((others.max() - others.mean()) / others.std())
    assert np.isclose(source_reference(database), np.median(best), rtol=1e-5)
    # a subset of keyframes (evenly spaced: 0, 11)
    assert np.isclose(source_reference(database, rows=2), np.median([best[0], best[11]]), rtol=1e-5)
    assert source_reference(database[:2]) == 1.0 and source_reference(np.zeros((0, 5))) == 1.0


@pytest.mark.parametrize("two_stage", [False, True])
def test_the_index_ranks_as_the_fused_scores(two_stage):
    rng = np.random.default_rng(1)
    network = rng.standard_normal((60, 16)).astype(np.float32)
    thumb = rng.standard_normal((60, 12)).astype(np.float32)
    network /= np.linalg.norm(network, axis=1, keepdims=True)
    thumb /= np.linalg.norm(thumb, axis=1, keepdims=True)
    # two-stage with a shortlist holding every keyframe: exactly the full pass's ranking (the mean and
    # deviation over all keyframes come from the moments, not from the shortlist)
    config = RetrievalConfig(exhaustive_max_keyframes=0 if two_stage else 10**6, coarse_dim=4, shortlist=60)
    index = AdaptiveIndex(network, thumb, config)
    assert index.exhaustive is not two_stage
    references = (source_reference(network), source_reference(thumb))
    assert np.allclose(index.references, references)
    for q in range(5):
        query_n = network[q] + 0.3 * rng.standard_normal(16).astype(np.float32)
        query_t = thumb[10 + q] + 0.3 * rng.standard_normal(12).astype(np.float32)
        query_n /= np.linalg.norm(query_n)
        query_t /= np.linalg.norm(query_t)
        expected = adaptive_scores(network @ query_n, thumb @ query_t, references, config.thumbnail_adaptive_power)[0]
        assert index.search(query_n, query_t, 8).tolist() == np.argsort(-expected, kind="stable")[:8].tolist()
        assert np.isclose(sum(index.last_shares), 1.0)


def test_empty_and_single_keyframe_index():
    empty = AdaptiveIndex(np.zeros((0, 4), np.float32), np.zeros((0, 3), np.float32), RetrievalConfig())
    assert empty.search(np.ones(4), np.ones(3), 10).tolist() == []
    single = AdaptiveIndex(np.eye(1, 4, dtype=np.float32), np.eye(1, 3, dtype=np.float32), RetrievalConfig())
    assert single.search(np.ones(4), np.ones(3), 10).tolist() == [0] and single.last_shares == (0.5, 0.5)
    with pytest.raises(ValueError, match="3 network rows but 2 thumbnail rows"):
        AdaptiveIndex(np.zeros((3, 4)), np.zeros((2, 3)), RetrievalConfig())


def _images(count: int, seed: int = 3) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [cv2.GaussianBlur(rng.integers(0, 256, (48, 64), dtype=np.uint8), (5, 5), 0) for _ in range(count)]


def _adaptive():
    return load_profile("default").replace(retrieval={"thumbnail_fusion": "adaptive", "thumbnail_weight": 0.0})


def test_prior_frames_weigh_the_two_per_query():
    rng = np.random.default_rng(4)
    images = _images(10)
    descriptors = rng.standard_normal((10, 24)).astype(np.float32)
    m = with_thumbnail_arrays(
        map_with_descriptors(descriptors, pca_dim=512), np.stack([thumbnail_descriptor(i) for i in images]), RetrievalConfig()
    )
    model = StubModel(24)
    model.next = descriptors[2] + 0.05 * rng.standard_normal(24).astype(np.float32)
    prior = RetrievalPrior(m, _adaptive(), model=model)
    assert prior.similarity == "given+thumbnail:adaptive" and prior.fusion == "adaptive"
    query_image = images[7]
    network_q = project(model.next, m.pca_mean, m.pca_components)[0]
    thumb_q = project(thumbnail_descriptor(query_image), m.thumbnail_pca_mean, m.thumbnail_pca_components)[0]
    references = (source_reference(m.keyframe_global_pca), source_reference(m.keyframe_thumbnail_pca))
    expected = adaptive_scores(m.keyframe_global_pca @ network_q, m.keyframe_thumbnail_pca @ thumb_q, references, 4.0)[0]
    assert prior.prior_frames(query_image, 10).tolist() == np.argsort(-expected, kind="stable").tolist()
    assert set(prior.last_timings) == {"network", "global_search"}


@pytest.mark.parametrize(
    "override, message",
    [
        ({"thumbnail_fusion": "sometimes"}, "thumbnail_fusion"),
        ({"thumbnail_fusion": "adaptive", "thumbnail_weight": 0.7}, "is the fixed fusion's weight"),
        ({"thumbnail_adaptive_power": -1.0}, "thumbnail_adaptive_power"),
    ],
)
def test_the_fusion_settings_are_validated(override, message):
    with pytest.raises(ProfileError, match=message):
        load_profile("default").replace(retrieval=override)


def test_bench_adaptive_entries_and_refused_flags(capsys):
    from hierloc.bench import main as bench_main
    from hierloc.bench.adaptive import adaptive_entries

    rng = np.random.default_rng(9)
    network = rng.standard_normal((20, 6)).astype(np.float32)
    thumbs = rng.standard_normal((20, 5)).astype(np.float32)
    network /= np.linalg.norm(network, axis=1, keepdims=True)
    thumbs /= np.linalg.norm(thumbs, axis=1, keepdims=True)
    queries_net, queries_thumb = network[:8] + 0.01, thumbs[:8] + 0.01
    rankings = {}
    projected = {"student": (network, queries_net), "thumbnail": (thumbs, queries_thumb)}
    entries = adaptive_entries({}, projected, rankings, [0.0, 4.0], recall=lambda top: {"R@1": float(np.mean(top[:, 0] == np.arange(8)))})
    assert set(entries) == set(rankings) == {"student+thumbnail:adaptive@0", "student+thumbnail:adaptive@4"}
    assert entries["student+thumbnail:adaptive@4"]["R@1"] == 1.0 and rankings["student+thumbnail:adaptive@0"].shape == (8, 20)
    assert entries["student+thumbnail:adaptive@0"]["thumbnail_share"]["mean"] == 0.5
    assert bench_main(["retrieval", "unused-dataset", "--methods", "student_int8", "--adaptive-powers", "2"]) != 0
    assert "only with the methods adaptive and thumbnail" in capsys.readouterr().err
    assert bench_main(["retrieval", "unused-dataset", "--methods", "thumbnail", "adaptive", "--adaptive-powers", "99"]) != 0
    assert "give powers from 0 to 64" in capsys.readouterr().err
