"""hierloc-bench map-scale's padding (issue 29): the real map first, unchanged, then far synthetic keyframes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import small_map

from hierloc.bench.map_scale import PADDING_POINTS, _random_descriptors, padded_map
from hierloc.map import Map


def test_padding_appends_far_keyframes_and_keeps_the_map():
    base = small_map(freak=False)
    padded = padded_map(base, 50)
    extra = 50 - base.num_keyframes
    assert padded.num_keyframes == 50 and padded.num_points == base.num_points + extra * PADDING_POINTS
    for name in ("keyframe_world_from_camera", "points_xyz", "points_descriptor", "keyframe_obs_point", "keyframe_obs_xy"):
        assert np.array_equal(np.asarray(padded.arrays[name])[: len(base.arrays[name])], np.asarray(base.arrays[name])), name
    far = np.asarray(padded.keyframe_world_from_camera)[base.num_keyframes :, 0, 3]
    assert far.min() >= 10_000.0  # nowhere near the real places
    assert (padded.track_lengths()[base.num_points :] == 2).all()
    assert padded_map(base, 2) is base  # nothing to add


def test_far_padding_keeps_every_real_keyframe_ahead_of_the_padding():
    """--padding far: each real keyframe's own descriptor, as a query, scores every real keyframe it
    is retrieved with above all padding (what keeps the real queries' prior frames real)."""
    from helpers import map_with_descriptors

    rng = np.random.default_rng(3)
    real = rng.standard_normal((12, 24)).astype(np.float32)
    real /= np.linalg.norm(real, axis=1, keepdims=True)
    base = map_with_descriptors(real, pca_dim=512)
    far = padded_map(base, 400, padding="far")
    pca = np.asarray(far.keyframe_global_pca)
    np.testing.assert_allclose(np.linalg.norm(pca, axis=1), 1.0, atol=1e-5)
    padding = pca[base.num_keyframes :]
    for query in pca[: base.num_keyframes]:
        assert (padding @ query).max() < query @ query  # its own keyframe first
    assert (pca[: base.num_keyframes] @ padding.T).mean() < 0  # far from the real ones on average
    random = padded_map(base, 400, padding="random")
    np.testing.assert_array_equal(np.asarray(random.keyframe_global_pca)[:12], pca[:12])  # the real rows untouched
    with pytest.raises(ValueError, match="padding"):
        padded_map(base, 400, padding="near")


def test_padding_carries_the_vocabulary_and_the_thumbnails():
    """A padded map matches and retrieves as a built one does: its padding points have their nearest
    words, its padding keyframes thumbnails (without them every place took exact matching and the
    re-rank was off: the 10,000-keyframe figures were not the default pipeline's)."""
    from hierloc.config import load_profile
    from hierloc.localize.match_index import assign_words, build_match_words
    from hierloc.localize.retrieval import with_thumbnail_arrays

    rng = np.random.default_rng(5)
    base = small_map(freak=False)
    words, points_word = build_match_words(np.asarray(base.points_descriptor), 4)
    thumbnails = rng.standard_normal((base.num_keyframes, 768)).astype(np.float32)
    base = base.with_arrays(match_words=words, points_word=points_word)
    base = with_thumbnail_arrays(base, thumbnails, load_profile("default").retrieval)
    padded = padded_map(base, 40)
    np.testing.assert_array_equal(padded.match_words, words)
    assert len(padded.points_word) == padded.num_points
    np.testing.assert_array_equal(np.asarray(padded.points_word)[: base.num_points], points_word)
    extra = np.asarray(padded.points_descriptor)[base.num_points :]
    np.testing.assert_array_equal(np.asarray(padded.points_word)[base.num_points :], assign_words(extra, words))
    for name in ("keyframe_thumbnail", "keyframe_thumbnail_pca"):
        assert len(padded.arrays[name]) == 40, name
        np.testing.assert_array_equal(np.asarray(padded.arrays[name])[: base.num_keyframes], np.asarray(base.arrays[name]))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(padded.keyframe_thumbnail_pca)[base.num_keyframes :], axis=1), 1.0, atol=1e-5)
    bare = padded_map(small_map(freak=False), 40)  # a map without them: none made up
    assert not bare.has("match_words") and not bare.has("keyframe_thumbnail")


def test_padding_descriptors_are_drawn_in_their_own_dtype():
    # drawn as int64 and cast, a 100,000-keyframe padding's 20 million observations took 20 GB: killed for memory
    rng = np.random.default_rng(0)
    rows = _random_descriptors(rng, 1000, 128, np.uint8)
    assert rows.dtype == np.uint8 and rows.shape == (1000, 128) and rows.min() == 0 and rows.max() == 255
    half = _random_descriptors(rng, 10, 64, np.float16)
    assert half.dtype == np.float16 and (half >= 0).all() and (half < 256).all() and (half == np.round(half)).all()
    assert _random_descriptors(rng, 0, 128, np.uint8).shape == (0, 128)


def test_observation_hashes_in_chunks_equal_the_whole_pass(monkeypatch):
    """The load's CSR-directions check sums its hashes chunk by chunk: the same sums as one pass over
    every observation, and a changed keypoint is still caught."""
    from hierloc.map import MapError, schema

    m = padded_map(small_map(freak=False), 30)
    a = {k: np.asarray(v) for k, v in m.arrays.items()}

    def whole_pass(rows, indptr, columns, xy, row_is_keyframe, num_points):  # the check before chunking
        row_of = np.repeat(rows, np.diff(indptr))
        keyframe, point = (row_of, columns) if row_is_keyframe else (columns, row_of)
        key = schema._mix64(keyframe.astype(np.uint64) * np.uint64(num_points + 1) + point.astype(np.uint64))
        bits = np.ascontiguousarray(xy, dtype=np.float32).view(np.uint32).astype(np.uint64)
        with_xy = schema._mix64(key ^ ((bits[:, 0] << np.uint64(32)) | bits[:, 1]))
        return int(key.sum(dtype=np.uint64)), int(with_xy.sum(dtype=np.uint64))

    directions = [
        (np.arange(m.num_keyframes), a["keyframe_obs_indptr"], a["keyframe_obs_point"], a["keyframe_obs_xy"], True, m.num_points),
        (np.arange(m.num_points), a["point_obs_indptr"], a["point_obs_keyframe"], a["point_obs_xy"], False, m.num_points),
    ]
    for chunk in (7, 100, 1 << 19):
        monkeypatch.setattr(schema, "HASH_CHUNK", chunk)
        for args in directions:
            assert schema._observation_hashes(*args) == whole_pass(*args)
        schema.check_csr_directions_agree(Path("m"), a)
        changed = dict(a, point_obs_xy=a["point_obs_xy"].copy())
        changed["point_obs_xy"][len(changed["point_obs_xy"]) // 2, 0] += 1.0
        with pytest.raises(MapError, match="point_obs_xy"):
            schema.check_csr_directions_agree(Path("m"), changed)


def test_a_loaded_map_is_memory_mapped_and_read_only(tmp_path):
    base = padded_map(small_map(freak=False), 30)
    loaded = Map.load(base.save(tmp_path / "m"))
    for name, array in loaded.arrays.items():
        assert isinstance(array, np.memmap) and not array.flags.writeable, name
        with pytest.raises(ValueError):
            array.reshape(-1)[:1] = 0
        np.testing.assert_array_equal(array, np.asarray(base.arrays[name]), err_msg=name)


def test_peak_rss_is_the_process_own_not_its_parent():
    """A child started by a large parent reports its own peak (ru_maxrss would carry the parent's
    over fork and exec: the 2.65 GB the first map-scale run reported)."""
    from hierloc.build.executors import peak_rss_mb, resident_mb

    held = np.ones(400 * 2**20, np.uint8)  # 400 MB, touched
    assert peak_rss_mb() >= 400 and resident_mb() >= 400
    command = [sys.executable, "-c", "from hierloc.build.executors import peak_rss_mb; print(peak_rss_mb())"]
    child = subprocess.run(command, capture_output=True, text=True, check=True)
    assert float(child.stdout) < 300, child.stdout
    del held


def test_same_frames_keeps_only_queries_with_the_smallest_maps_prior_frames():
    from hierloc.bench.map_scale import same_frames_p50

    small = [{"a": ([1, 2], 10.0), "b": ([3], 20.0), "c": ([4], 30.0)}, {"a": ([1, 2], 12.0), "b": ([3], 22.0), "c": ([4], 30.0)}]
    large = [{"a": ([1, 2], 11.0), "b": ([3], 40.0), "c": ([900], 99.0)}, {"a": ([1, 2], 13.0), "b": ([3], 44.0), "c": ([4], 99.0)}]
    same, p50s = same_frames_p50([small, large])
    assert same == ["a", "b"]  # c retrieved padding in one round of the large map
    assert p50s == [16.0, 27.0]  # medians over rounds (a 11 / 12, b 21 / 42), then over the queries
