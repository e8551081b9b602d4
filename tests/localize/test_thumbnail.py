"""The fused global retrieval (issue 32): the keyframes' thumbnails, their PCA, the weighted cosine sum."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from helpers import StubModel, map_with_descriptors, tiny_map

from hierloc.bench.retrieval import reciprocal_rank_fusion
from hierloc.config import ProfileError, RetrievalConfig, load_profile
from hierloc.localize.retrieval import (
    GlobalIndex,
    RetrievalPrior,
    project,
    refit_global_pca,
    with_thumbnail_arrays,
)
from hierloc.localize.thumbnail import (
    THUMBNAIL_DIM,
    fused_database,
    fused_query,
    fused_scores,
    thumbnail_descriptor,
)
from hierloc.map import Map, MapError


def test_fused_scores_on_a_known_case():
    database = np.eye(2, dtype=np.float32)
    student_q, thumb_q = np.array([0.6, 0.8], np.float32), np.array([1.0, 0.0], np.float32)
    # (1 - w) x [0.6, 0.8] + w x [1, 0]
    assert np.allclose(fused_scores(database, student_q, database, thumb_q, 0.25), [[0.7, 0.6]])
    assert np.allclose(fused_scores(database, student_q, database, thumb_q, 0.0), [[0.6, 0.8]])
    assert np.allclose(fused_scores(database, student_q, database, thumb_q, 1.0), [[1.0, 0.0]])
    # the same case as the runtime searches it: one inner product over the concatenation
    fused = fused_database(database, database, 0.25, coarse_dim=2)
    assert np.allclose(fused @ fused_query(student_q, thumb_q, coarse_dim=2), [0.7, 0.6])


@pytest.mark.parametrize("coarse_dim", [1, 4, 10, 64])
def test_concatenated_search_equals_the_fused_scores(coarse_dim):
    rng = np.random.default_rng(0)
    student = rng.standard_normal((40, 12)).astype(np.float32)
    thumb = rng.standard_normal((40, 7)).astype(np.float32)
    student_q, thumb_q = student[3] + 0.3 * rng.standard_normal(12), thumb[9] + 0.3 * rng.standard_normal(7)
    expected = fused_scores(student, student_q, thumb, thumb_q, 0.6)[0]
    database = fused_database(student, thumb, 0.6, coarse_dim)
    query = fused_query(student_q.astype(np.float32), thumb_q.astype(np.float32), coarse_dim)
    assert np.allclose(database @ query, expected, atol=1e-5)
    index = GlobalIndex(database, RetrievalConfig(coarse_dim=coarse_dim, exhaustive_max_keyframes=10**6))
    assert index.search(query, 5).tolist() == np.argsort(-expected, kind="stable")[:5].tolist()


def test_rank_fusion_on_a_known_case():
    a, b = np.array([[0.9, 0.5, 0.1]]), np.array([[0.1, 0.2, 0.3]])  # ranks 1 2 3 and 3 2 1
    fused = reciprocal_rank_fusion(a, b, 0.5, k=1.0)
    assert np.allclose(fused, [[0.5 / 2 + 0.5 / 4, 0.5 / 3 + 0.5 / 3, 0.5 / 4 + 0.5 / 2]])


def test_area_thumbnail_is_opencvs_inter_area_at_any_size():
    """The fractional-area path (the image's integral at fractional cell corners) gives OpenCV's INTER_AREA
    result: exact values on known images, the same pixels on random ones, whole multiples and small images
    through OpenCV itself."""
    import cv2

    from hierloc.localize.thumbnail import area_thumbnail

    np.testing.assert_array_equal(area_thumbnail(np.full((37, 50), 7, np.uint8)), np.full((24, 32), 7.0, np.float32))
    halves = np.zeros((36, 48), np.uint8)
    halves[:, 24:] = 200  # 1.5 pixels a cell: cells 0-15 see the dark half only, 16-31 the bright one
    expected = np.zeros((24, 32), np.float32)
    expected[:, 16:] = 200
    np.testing.assert_array_equal(area_thumbnail(halves), expected)
    rng = np.random.default_rng(8)
    differing = total = 0
    for rows, cols in ((370, 1226), (211, 333), (481, 641), (700, 1000), (480, 640), (24, 32), (25, 33), (10, 12)):
        image = rng.integers(0, 256, (rows, cols)).astype(np.uint8)
        ours = area_thumbnail(image)
        assert ours.shape == (24, 32) and ours.dtype == np.float32
        reference = cv2.resize(image, (32, 24), interpolation=cv2.INTER_AREA).astype(np.float32)
        assert np.abs(ours - reference).max() <= 1  # a rounding tie at most
        differing, total = differing + int((ours != reference).sum()), total + ours.size
    assert differing <= 0.001 * total


def test_thumbnail_descriptor_is_unit_and_patch_normalised():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    descriptor = thumbnail_descriptor(image)
    assert descriptor.shape == (THUMBNAIL_DIM,) and np.isclose(np.linalg.norm(descriptor), 1.0)
    # an affine change of brightness is normalised away, patch by patch
    brighter = np.clip(image.astype(np.float32) * 0.5 + 40, 0, 255).astype(np.uint8)
    assert float(descriptor @ thumbnail_descriptor(brighter)) > 0.99
    with pytest.raises(ValueError, match="empty"):
        thumbnail_descriptor(np.zeros((0, 0), np.uint8))


def _images(count: int, seed: int = 3) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [cv2.GaussianBlur(rng.integers(0, 256, (48, 64), dtype=np.uint8), (5, 5), 0) for _ in range(count)]


def _fused_map(images, descriptors):
    base = map_with_descriptors(descriptors, pca_dim=512)
    thumbnails = np.stack([thumbnail_descriptor(image) for image in images])
    return with_thumbnail_arrays(base, thumbnails, RetrievalConfig())


def _profile(weight: float):
    return load_profile("default").replace(retrieval={"thumbnail_fusion": "fixed", "thumbnail_weight": weight})


def test_prior_frames_fuse_the_two_similarities():
    rng = np.random.default_rng(4)
    images = _images(10)
    descriptors = rng.standard_normal((10, 24)).astype(np.float32)
    m = _fused_map(images, descriptors)
    model = StubModel(24)
    model.next = descriptors[2]  # the network says keyframe 2, the image is keyframe 7's
    query_image = images[7]
    assert RetrievalPrior(m, _profile(0.0), model=model).prior_frames(query_image, 3)[0] == 2
    assert RetrievalPrior(m, _profile(1.0), model=model).prior_frames(query_image, 3)[0] == 7
    prior = RetrievalPrior(m, _profile(0.4), model=model)
    assert prior.similarity == "given+thumbnail@0.4"
    student_q = project(descriptors[2], m.pca_mean, m.pca_components)[0]
    thumb_q = project(thumbnail_descriptor(query_image), m.thumbnail_pca_mean, m.thumbnail_pca_components)[0]
    expected = fused_scores(m.keyframe_global_pca, student_q, m.keyframe_thumbnail_pca, thumb_q, 0.4)[0]
    assert prior.prior_frames(query_image, 10).tolist() == np.argsort(-expected, kind="stable").tolist()


@pytest.mark.parametrize(
    "retrieval, said",
    [
        ({"thumbnail_fusion": "fixed", "thumbnail_weight": 0.8}, "thumbnail_weight 0.8"),
        ({"thumbnail_fusion": "adaptive", "thumbnail_weight": 0.0}, "thumbnail_fusion adaptive"),
    ],
)
def test_a_map_without_thumbnails_falls_back_to_the_network_and_says_so(caplog, retrieval, said):
    rng = np.random.default_rng(5)
    descriptors = rng.standard_normal((8, 16)).astype(np.float32)
    m = map_with_descriptors(descriptors, pca_dim=512)
    model = StubModel(16)
    model.next = descriptors[5] + 0.1
    profile = load_profile("default").replace(retrieval=retrieval)
    with caplog.at_level(logging.INFO, logger="hierloc"):
        prior = RetrievalPrior(m, profile, model=model)
    assert prior.fusion == "none" and prior.thumbnail_weight == 0.0 and prior.similarity == "given"
    assert "no keyframe thumbnails" in caplog.text and "network alone" in caplog.text and said in caplog.text
    alone = RetrievalPrior(m, _profile(0.0), model=model)
    image = _images(1)[0]
    assert prior.prior_frames(image, 8).tolist() == alone.prior_frames(image, 8).tolist()
    assert RetrievalPrior(tiny_map(0), profile, model=StubModel(8)).prior_frames(image, 5).shape == (0,)


def test_empty_map_and_empty_query():
    prior = RetrievalPrior(tiny_map(0), _profile(0.7), model=StubModel(8))
    assert prior.thumbnail_weight == 0.0
    frames = prior.prior_frames(np.zeros((48, 64), np.uint8), 10)
    assert frames.shape == (0,) and frames.dtype == np.int32
    m = _fused_map(_images(4), np.random.default_rng(6).standard_normal((4, 8)).astype(np.float32))
    with pytest.raises(ValueError, match="empty"):
        RetrievalPrior(m, _profile(0.7), model=StubModel(8)).prior_frames(np.zeros((0, 64), np.uint8), 3)


def test_schema_refuses_a_wrong_shaped_or_partial_thumbnail(tmp_path):
    m = _fused_map(_images(5), np.random.default_rng(7).standard_normal((5, 8)).astype(np.float32))
    with pytest.raises(MapError, match=r"keyframe_thumbnail\.npy: shape is \(5, 100\), expected \(5, 768\)"):
        m.with_arrays(keyframe_thumbnail=np.zeros((5, 100), np.float32))
    with pytest.raises(MapError, match=r"keyframe_thumbnail_pca\.npy: shape"):
        m.with_arrays(keyframe_thumbnail_pca=np.zeros((4, m.keyframe_thumbnail_pca.shape[1]), np.float32))
    partial = dict(m.arrays)
    del partial["thumbnail_pca_components"]
    broken = Map(m.keyframe_names, m.cameras, partial, m.units, dict(m.metadata), None, m.descriptor)
    with pytest.raises(MapError, match=r"thumbnail_pca_components\.npy: the thumbnail descriptor needs all"):
        broken.validate(tmp_path / "map")
    m.save(tmp_path / "map")
    loaded = Map.load(tmp_path / "map")
    assert np.array_equal(loaded.keyframe_thumbnail, m.keyframe_thumbnail)
    assert loaded.metadata["thumbnail_descriptor"]["dim"] == THUMBNAIL_DIM


def test_weight_is_validated():
    with pytest.raises(ProfileError, match="thumbnail_weight"):
        load_profile("default").replace(retrieval={"thumbnail_weight": 1.5})


def test_refit_adds_thumbnails_to_an_old_map_and_keeps_them(tmp_path, run_hierloc):
    images = _images(6)
    m = map_with_descriptors(np.random.default_rng(8).standard_normal((6, 8)).astype(np.float32), pca_dim=512)
    folder = tmp_path / "images"
    folder.mkdir()
    for name, image in zip(m.keyframe_names, images):
        cv2.imwrite(str(folder / name), image)
    m.save(tmp_path / "old")
    status, out, _ = run_hierloc("map", "refit-retrieval", tmp_path / "old", "--images", folder, "--out", tmp_path / "new")
    assert status == 0 and "thumbnails added" in out
    new = Map.load(tmp_path / "new")
    expected = np.stack([thumbnail_descriptor(image) for image in images])
    assert np.allclose(new.keyframe_thumbnail, expected, atol=1e-6)
    assert new.summary()["thumbnail_descriptor"]["pca_dim"] == new.thumbnail_pca_components.shape[1]
    # refitted again without images: the thumbnails stay, their PCA refitted under the new whitening
    again = refit_global_pca(new, RetrievalConfig(whitening=0.0))
    assert np.array_equal(again.keyframe_thumbnail, new.keyframe_thumbnail)
    assert again.metadata["thumbnail_descriptor"]["whitening"] == 0.0
    status, _, err = run_hierloc("map", "refit-retrieval", tmp_path / "old", "--images", tmp_path / "none", "--out", tmp_path / "x")
    assert status != 0 and "--images is not a folder" in err


def test_bench_fused_entries_on_a_known_case():
    """``hierloc-bench retrieval``'s fused method: the weighted sum and the rank fusion of a network and
    the thumbnail, R@k over all queries and each half, the sums handed on to the re-ranking."""
    from hierloc.bench.retrieval import fused_entries

    rng = np.random.default_rng(9)
    network = rng.standard_normal((20, 6)).astype(np.float32)
    thumbs = rng.standard_normal((20, 5)).astype(np.float32)
    # queries 0-3: the network finds them (thumbnail noise), 4-7: the thumbnail does (network noise)
    queries_net = np.concatenate([network[:4], rng.standard_normal((4, 6))]).astype(np.float32)
    queries_thumb = np.concatenate([rng.standard_normal((4, 5)), thumbs[4:8]]).astype(np.float32)
    spec = {"correct": lambda q, retrieved: retrieved == q, "halves": {"first_half": [0, 1, 2, 3], "second_half": [4, 5, 6, 7]}}
    rankings = {}
    described = {"student": (network, queries_net), "thumbnail": (thumbs, queries_thumb)}
    entries = fused_entries(spec, described, [0.0, 1.0], RetrievalConfig(whitening=0.0), rankings)
    assert entries["student+thumbnail@0"]["first_half"]["R@1"] == 1.0
    assert entries["student+thumbnail@1"]["second_half"]["R@1"] == 1.0
    assert entries["student+thumbnail:rrf@1"]["second_half"]["R@1"] == 1.0
    assert set(rankings) == {"student+thumbnail@0", "student+thumbnail@1"} and rankings["student+thumbnail@0"].shape == (8, 20)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--methods", "student_int8", "--thumbnail-weights", "0.5"], "only with the methods fused and thumbnail"),
        (["--methods", "thumbnail", "fused", "--thumbnail-weights", "1.5"], "give weights from 0 to 1"),
    ],
)
def test_bench_refuses_thumbnail_weights_it_cannot_use(argv, message, capsys):
    from hierloc.bench import main as bench_main

    assert bench_main(["retrieval", "unused-dataset", *argv]) != 0
    assert message in capsys.readouterr().err
