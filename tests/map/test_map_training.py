"""Issue 32: ``hierloc-export train-retrieval``, the map's covisibility as the supervision (needs torch)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="the export tests need the [export] extra (torch)")
pytest.importorskip("onnx", reason="the export tests need the [export] extra (onnx)")

from test_map_retrieval import OBSERVED, line_map, textured_map  # noqa: E402

from hierloc.map import Map  # noqa: E402

pytestmark = pytest.mark.export


def test_supervision_from_covisibility_on_a_hand_made_graph():
    from hierloc_export.map_retrieval import covisibility_supervision, shared_points

    map = line_map([list(p) for p in OBSERVED])
    shared = shared_points(map)
    assert shared[0, 1] == 10 and shared[0, 3] == 2 and shared[0, 4] == 1 and shared[3, 4] == 9 and shared[2, 5] == 0
    assert list(np.diag(shared)) == [10, 10, 10, 10, 10, 10]
    positives, negatives = covisibility_supervision(map, positive_share=0.2)
    # keyframe 3 shares exactly 20 % of its points with 0-2: a positive; keyframe 4 (10 %) is not
    assert [list(np.flatnonzero(row)) for row in positives] == [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2, 4], [3], []]
    assert [list(np.flatnonzero(row)) for row in negatives] == [[5], [5], [5], [5], [5], [0, 1, 2, 3, 4]]
    _, loose = covisibility_supervision(map, positive_share=0.2, negative_share=0.1)
    assert list(np.flatnonzero(loose[0])) == [4, 5] and list(np.flatnonzero(loose[4])) == [0, 1, 2, 5]


@pytest.mark.slow
def test_training_is_deterministic_with_a_seed(tmp_path):
    from hierloc_export.map_retrieval import TrainConfig, train_map_retrieval

    map, images = textured_map(tmp_path)
    source = map.save(tmp_path / "map")
    before = (source / "manifest.json").read_bytes()
    config = TrainConfig(steps=3, batch_size=4, augmentations=1, refresh_every=2, seed=7)
    runs = [train_map_retrieval(source, images, tmp_path / f"out{i}", config=config, progress=False) for i in range(2)]
    other = train_map_retrieval(source, images, tmp_path / "other", config=TrainConfig(**{**config.to_dict(), "seed": 8}), progress=False)
    assert (source / "manifest.json").read_bytes() == before  # MAP untouched
    first, second, third = (Map.load(tmp_path / n) for n in ("out0", "out1", "other"))
    assert np.array_equal(first.retrieval_graph_onnx, second.retrieval_graph_onnx)
    assert np.array_equal(first.keyframe_global_pca, second.keyframe_global_pca)
    assert not np.array_equal(first.retrieval_graph_onnx, third.retrieval_graph_onnx)
    assert runs[0]["loss_first"] == runs[1]["loss_first"] and other["anchors"] == 5  # keyframe 5 has no positive
    assert first.metadata["global_descriptor"]["descriptor_space"].startswith("map-trained:")
    assert first.summary()["retrieval"].startswith("the map's own")


def test_train_retrieval_refuses_to_overwrite_its_map(tmp_path):
    from hierloc_export.cli import main

    map, images = textured_map(tmp_path)
    source = map.save(tmp_path / "map")
    assert main(["train-retrieval", str(source), "--images", str(images), "--out", str(source)]) != 0
    assert main(["train-retrieval", str(source), "--images", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) != 0
    assert main(["train-retrieval", str(source), "--images", str(images), "--out", str(tmp_path / "o"), "--steps", "0"]) != 0
