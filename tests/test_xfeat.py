"""XFeat local features: the numba post-processing against the torch reference, the shipped graphs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hierloc.config import FeaturesConfig, ProfileError, RetrievalConfig, load_profile
from hierloc.features import read_image
from hierloc.xfeat import (
    FeatureError,
    XFeatExtractor,
    XFeatPostprocess,
    network_size,
    resolve_model_path,
)

FIXTURE = Path(__file__).parent / "fixtures" / "xfeat_reference.npz"


@pytest.fixture(scope="module")
def reference():
    with np.load(FIXTURE, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def test_postprocess_equals_the_torch_reference(reference):
    post = XFeatPostprocess(160, 128, int(reference["crop_top_k"]))
    keypoints, scores, descriptors = post(reference["crop_descriptors"], reference["crop_keypoint_logits"], reference["crop_reliability"])
    assert len(keypoints) == len(reference["crop_ref_keypoints"]) == 300  # top-k truncated
    np.testing.assert_array_equal(keypoints, reference["crop_ref_keypoints"])  # same pixels, same order
    np.testing.assert_allclose(scores, reference["crop_ref_scores"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(descriptors, reference["crop_ref_descriptors"], atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    assert (np.diff(scores) <= 0).all() and (scores > 0).all()


def test_postprocess_known_case_and_empty_input():
    h, w = 4, 6
    logits = np.zeros((65, h, w), np.float32)
    logits[64] = 20.0  # every cell says "no keypoint": nothing passes the 0.05 threshold
    dense = np.zeros((64, h, w), np.float32)
    dense[3] = 2.0  # a constant field: every bicubic sample inside normalises to the unit vector e3
    reliability = np.full((1, h, w), 0.5, np.float32)
    post = XFeatPostprocess(w * 8, h * 8, max_keypoints=10)
    keypoints, scores, descriptors = post(dense, logits, reliability)
    assert keypoints.shape == (0, 2) and scores.shape == (0,) and descriptors.shape == (0, 64)
    # one peak: cell (row 2, col 3), pixel channel 8 * 5 + 1 -> pixel (x, y) = (3*8 + 1, 2*8 + 5)
    logits[64] = 0.0
    logits[8 * 5 + 1, 2, 3] = 10.0
    keypoints, scores, descriptors = post(dense, logits, reliability)
    assert keypoints.tolist() == [[25, 21]]
    softmax = np.exp(10.0) / (np.exp(10.0) + 64)
    assert scores[0] == pytest.approx(softmax * 0.5, rel=1e-5)
    np.testing.assert_allclose(descriptors[0], np.eye(64, dtype=np.float32)[3], atol=1e-6)


def test_shipped_graph_sizes_and_refusals(tmp_path):
    assert network_size(640, 427) == (640, 416)
    assert network_size(640, 194) == (640, 192)
    for size in ((640, 480), (640, 416), (640, 352), (640, 192)):
        assert resolve_model_path("default", *size).is_file()
    with pytest.raises(FileNotFoundError, match="hierloc-export xfeat"):
        resolve_model_path("default", 320, 320)
    with pytest.raises(FeatureError, match="smaller than 32"):
        network_size(640, 20)
    not_xfeat = Path(__file__).parents[1] / "models" / "mobilenetvlad_w1_densevlad256.onnx"
    extractor = XFeatExtractor(FeaturesConfig(kind="xfeat", xfeat_model=str(not_xfeat)), RetrievalConfig(providers=["cpu"]))
    with pytest.raises(FeatureError, match="not a hierloc XFeat model"):
        extractor.network(640, 480)
    wrong_size = XFeatExtractor(
        FeaturesConfig(kind="xfeat", xfeat_model=str(resolve_model_path("default", 640, 416))), RetrievalConfig(providers=["cpu"])
    )
    with pytest.raises(FeatureError, match=r"expected one static \[1, 1, 480, 640\]"):
        wrong_size.network(640, 480)


def test_profile_kind_is_validated(tmp_path):
    assert load_profile("xfeat").features.kind == "xfeat"
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: default\nfeatures:\n  kind: orb\n")
    with pytest.raises(ProfileError, match="features.kind must be one of sift, xfeat"):
        load_profile(bad)


@pytest.mark.data
def test_shipped_graph_and_runtime_reproduce_the_reference_frame(reference, dataset):
    """The 640x480 ONNX graph + numba post-processing vs torch + the reference on a real frame."""
    image = read_image(dataset("templering") / "images" / "templeR0001.png")
    extractor = XFeatExtractor(
        FeaturesConfig(kind="xfeat", max_keypoints=int(reference["frame_top_k"])), RetrievalConfig(providers=["cpu"])
    )
    keypoints, scores, descriptors = extractor.network(640, 480)(image)
    expected = reference["frame_ref_keypoints"].astype(np.int32)
    # the graph differs from torch by < 1e-4 (models/README.md): the same keypoints, while the
    # order of nearly tied scores may change
    found = {tuple(k): i for i, k in enumerate(keypoints.tolist())}
    assert len(keypoints) == len(expected)
    rows = [found.get(tuple(k), -1) for k in expected.tolist()]
    assert np.mean(np.array(rows) >= 0) >= 0.99
    top = np.array(rows[:100])
    assert (top >= 0).all()
    np.testing.assert_allclose(descriptors[top], reference["frame_ref_descriptors"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(np.sort(scores)[::-1], reference["frame_ref_scores"], atol=1e-4, rtol=0)
    features = extractor(image)
    np.testing.assert_allclose(features.keypoints[:5], keypoints[:5] + 0.5)  # hierloc pixels
    # the governor's knob: fewer keypoints are the best ones of the same frame
    fewer = extractor(image, max_keypoints=100)
    assert len(fewer.keypoints) == 100
    np.testing.assert_array_equal(fewer.keypoints, features.keypoints[:100])
    np.testing.assert_array_equal(fewer.descriptors, features.descriptors[:100])
