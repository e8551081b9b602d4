"""XFeat local features: the numba post-processing against the torch reference, the shipped graphs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hierloc.config import FeaturesConfig, ProfileError, RetrievalConfig, load_profile
from hierloc.features.xfeat import (
    FeatureError,
    XFeatExtractor,
    XFeatPostprocess,
    network_size,
    resolve_model_path,
)
from hierloc.images import read_image

FIXTURE = Path(__file__).parents[1] / "fixtures" / "xfeat_reference.npz"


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


def _bicubic_reference(dense, x, y, width, height):
    """One descriptor as the reference samples it (grid_sample bicubic, A = -0.75, zero padding,
    normalised by W-1, H-1 with align_corners=False), written out independently of the kernel."""

    def weights(t):
        a = -0.75
        near = lambda d: ((a + 2) * d - (a + 3)) * d * d + 1  # noqa: E731
        far = lambda d: ((a * d - 5 * a) * d + 8 * a) * d - 4 * a  # noqa: E731
        return [far(t + 1), near(t), near(1 - t), far(2 - t)]

    dense = dense / np.maximum(np.linalg.norm(dense, axis=0), 1e-12)  # F.normalize of the dense map first
    c, h, w = dense.shape
    ux = ((2 * x / (width - 1)) * w - 1) / 2
    uy = ((2 * y / (height - 1)) * h - 1) / 2
    x0, y0 = int(np.floor(ux)), int(np.floor(uy))
    out = np.zeros(c)
    for dy, wy in enumerate(weights(uy - y0)):
        for dx, wx in enumerate(weights(ux - x0)):
            yy, xx = y0 - 1 + dy, x0 - 1 + dx
            if 0 <= yy < h and 0 <= xx < w:
                out += wy * wx * dense[:, yy, xx]
    return out / np.linalg.norm(out)


def test_subpixel_refinement_known_peak_and_empty_input():
    h, w = 4, 6
    logits = np.full((65, h, w), -30.0, np.float32)
    dense = np.zeros((64, h, w), np.float32)
    dense[0] = np.arange(w, dtype=np.float32)[None, :] + 1.0  # varies along x: the sample shows where it was taken
    dense[1] = 2.0
    reliability = np.full((1, h, w), 0.5, np.float32)
    post = XFeatPostprocess(w * 8, h * 8, max_keypoints=10, subpixel=True)
    logits[64] = 20.0  # nothing passes the threshold
    keypoints, scores, descriptors = post(dense, logits, reliability)
    assert keypoints.shape == (0, 2) and keypoints.dtype == np.float32 and scores.shape == (0,) and descriptors.shape == (0, 64)
    # a peak split 3:1 between pixels (25, 21) and (26, 21) of cell (row 2, col 3): the heatmap is
    # 0.75 / 0.25 there and ~0 around (the rest of the cell at -30), so the 3x3 centroid is x = 25.25
    logits[64] = -30.0
    logits[8 * 5 + 1, 2, 3] = 10.0
    logits[8 * 5 + 2, 2, 3] = 10.0 - np.log(3.0)
    keypoints, scores, descriptors = post(dense, logits, reliability)
    np.testing.assert_allclose(keypoints, [[25.25, 21.0]], atol=1e-5)
    assert scores[0] == pytest.approx(0.75 * 0.5, rel=1e-5)  # scored at the integer peak, as the reference
    np.testing.assert_allclose(descriptors[0], _bicubic_reference(dense, 25.25, 21.0, w * 8, h * 8), atol=1e-6)
    plain_keypoints, plain_scores, plain_descriptors = XFeatPostprocess(w * 8, h * 8, max_keypoints=10)(dense, logits, reliability)
    assert plain_keypoints.tolist() == [[25, 21]] and plain_scores[0] == scores[0]
    np.testing.assert_allclose(plain_descriptors[0], _bicubic_reference(dense, 25.0, 21.0, w * 8, h * 8), atol=1e-6)
    assert abs(plain_descriptors[0, 0] - descriptors[0, 0]) > 1e-4  # the descriptor moved with the keypoint
    # three tied pixels on the top border, (8, 0), (9, 0), (9, 1) at 1/3 each (NMS keeps all three:
    # none is exceeded), the rest ~0: windows clipped at y = 0, offsets beyond 0.5 clamped
    logits[:] = -30.0
    logits[64] = 20.0
    logits[[0, 1, 9], 0, 1] = 40.0  # cell (row 0, col 1): pixel channels 0, 1, 8 + 1
    keypoints, _, _ = post(dense, logits, reliability)
    expected = [[8.5, 1 / 3], [9 - 1 / 3, 1 / 3], [9 - 1 / 3, 0.5]]  # (8, 0): dx = 2/3 -> 0.5; (9, 1): dy = -2/3 -> -0.5
    np.testing.assert_allclose(sorted(keypoints.tolist(), key=lambda k: (k[1], k[0])), expected, atol=1e-5)


def test_subpixel_keeps_the_reference_selection(reference):
    """On the reference crop: the same keypoints (order, scores), each moved by at most 0.5 px."""
    post = XFeatPostprocess(160, 128, int(reference["crop_top_k"]), subpixel=True)
    keypoints, scores, descriptors = post(reference["crop_descriptors"], reference["crop_keypoint_logits"], reference["crop_reliability"])
    np.testing.assert_allclose(scores, reference["crop_ref_scores"], atol=1e-6, rtol=0)
    offsets = keypoints - reference["crop_ref_keypoints"]
    assert np.abs(offsets).max() <= 0.5 and np.abs(offsets).mean() > 0.01
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)


def test_shipped_graph_sizes_and_refusals(tmp_path):
    assert network_size(640, 427) == (640, 416)
    assert network_size(640, 194) == (640, 192)
    for size in ((640, 480), (640, 416), (640, 352), (640, 192), (800, 576), (800, 512), (800, 448), (800, 224)):
        assert resolve_model_path("default", *size).is_file()
    with pytest.raises(FileNotFoundError, match="hierloc-export xfeat"):
        resolve_model_path("default", 320, 320)
    with pytest.raises(FeatureError, match="smaller than 32"):
        network_size(640, 20)
    not_xfeat = Path(__file__).parents[2] / "models" / "mobilenetvlad_w1_densevlad256.onnx"
    extractor = XFeatExtractor(FeaturesConfig(kind="xfeat", xfeat_model=str(not_xfeat)), RetrievalConfig(providers=["cpu"]))
    with pytest.raises(FeatureError, match="not a hierloc XFeat model"):
        extractor.network(640, 480)
    # a frame whose working size has no graph is a ValueError (replay and serve record it, and go on)
    from hierloc.features.xfeat import MissingGraphError

    shipped = XFeatExtractor(FeaturesConfig(kind="xfeat", root_sift=False), RetrievalConfig(providers=["cpu"]))
    with pytest.raises(MissingGraphError, match="no shipped XFeat graph for a 320x320 input") as caught:
        shipped(np.zeros((320, 320), np.uint8))
    assert isinstance(caught.value, ValueError)
    wrong_size = XFeatExtractor(
        FeaturesConfig(kind="xfeat", xfeat_model=str(resolve_model_path("default", 640, 416))), RetrievalConfig(providers=["cpu"])
    )
    with pytest.raises(FeatureError, match=r"expected one static \[1, 1, 480, 640\]"):
        wrong_size.network(640, 480)


def test_profile_kind_is_validated(tmp_path):
    assert load_profile("xfeat").features.kind == "xfeat"
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: default\nfeatures:\n  kind: orb\n")
    with pytest.raises(ProfileError, match="features.kind: must be one of sift, xfeat"):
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


@pytest.mark.data
def test_describe_at_a_smaller_scale_matches_a_view_from_further_away(dataset):
    """``describe_scaled`` (build.descriptor_scales): at scale 1 it reproduces the detected
    descriptors exactly; a 2x zoomed-in view described at 0.5 is closer to the original view's
    descriptors at the same points than its own (measured: mean cosine 0.82 at 1, 0.92 at 0.5)."""
    import cv2

    from hierloc.images import to_grayscale

    image = to_grayscale(read_image(dataset("templering") / "images" / "templeR0001.png"))
    extractor = XFeatExtractor(FeaturesConfig(kind="xfeat"), RetrievalConfig(providers=["cpu"]))
    features = extractor(image)
    same = extractor.describe_scaled(image, features.keypoints, [1.0])
    assert same.shape == (1, len(features), 64)
    np.testing.assert_allclose(same[0], features.descriptors, atol=1e-6, rtol=0)
    # the centre quarter at twice the size: a camera twice as close
    zoomed = cv2.resize(image[120:360, 160:480], (640, 480), interpolation=cv2.INTER_LINEAR)
    close = extractor(zoomed)
    # a hierloc pixel x of the zoomed view is 160 + x / 2 of the original (both centre-at-0.5)
    in_original = close.keypoints / 2.0 + np.array([160.0, 120.0])
    far = extractor.network(640, 480).describe(image, in_original, 1.0)
    shrunk = extractor.describe_scaled(zoomed, close.keypoints, [0.5])[0]
    np.testing.assert_allclose(np.linalg.norm(shrunk, axis=1), 1.0, atol=1e-5)
    own = float(np.mean(np.sum(far * close.descriptors, axis=1)))
    at_half = float(np.mean(np.sum(far * shrunk, axis=1)))
    assert at_half > own + 0.05, (own, at_half)
    assert extractor.describe_scaled(image, np.zeros((0, 2)), [0.5, 0.7]).shape == (2, 0, 64)
    with pytest.raises(ValueError, match=r"describe scale must be in \(0, 1\]"):
        extractor.network(640, 480).describe(image, features.keypoints[:3], 1.5)


def test_descriptor_scales_are_validated(tmp_path):
    assert load_profile("xfeat").build.descriptor_scales == [0.7]
    for body, message in (
        ("base: default\nbuild:\n  descriptor_scales: [0.7]\n", "applies to features.kind xfeat only"),
        ("base: xfeat\nbuild:\n  descriptor_scales: [1.0]\n", "distinct factors below 1"),
        ("base: xfeat\nbuild:\n  descriptor_scales: [0.7, 0.7]\n", "distinct factors below 1"),
        ("base: xfeat\nbuild:\n  descriptor_scales: [0.1]\n", r"descriptor_scales must be in \[0.25, 1.0\], got 0.1"),
        ("base: xfeat\nbuild:\n  descriptor_scales: [0.3, 0.4, 0.5, 0.6, 0.8]\n", "at most 4"),
        ("base: xfeat\nbuild:\n  descriptor_scales: 0.7\n", "expected a list"),
    ):
        bad = tmp_path / "bad.yaml"
        bad.write_text(body)
        with pytest.raises(ProfileError, match=message):
            load_profile(bad)


@pytest.mark.data
def test_input_scale_picks_the_larger_graph_and_keeps_working_pixels(dataset):
    """features.xfeat_input_scale 1.25: a 640x480 frame runs the 800x576 graph (x 1.25, y 1.2: the
    multiples of 32), keypoints come back in the working image's pixels, where detections shared
    with the 1.0 input agree without offset (measured: 46 % within 1 px, median offset 0.08 / 0.05 px)."""
    image = read_image(dataset("templering") / "images" / "templeR0001.png")
    plain = XFeatExtractor(FeaturesConfig(kind="xfeat", xfeat_subpixel=True), RetrievalConfig(providers=["cpu"]))(image)
    extractor = XFeatExtractor(
        FeaturesConfig(kind="xfeat", xfeat_subpixel=True, xfeat_input_scale=1.25), RetrievalConfig(providers=["cpu"])
    )
    larger = extractor(image)
    assert set(extractor._networks) == {(800, 576)} and larger.scale == 1.0
    assert (larger.keypoints >= 0).all() and (larger.keypoints <= [640, 480]).all()
    distance = np.linalg.norm(plain.keypoints[:, None] - larger.keypoints[None], axis=2)
    near = distance.min(axis=1) < 1.0
    assert near.mean() > 0.35
    offset = np.median(larger.keypoints[distance.argmin(axis=1)][near] - plain.keypoints[near], axis=0)
    assert np.abs(offset).max() < 0.2, offset


def test_both_extractors_share_the_aspect_rule():
    """SIFT and XFeat (features/base.py) scale a camera to a uniformly resized frame and refuse a
    frame of another aspect; XFeat used to rescale it anisotropically without a word."""
    from hierloc.features import SiftExtractor
    from hierloc.geometry import Camera

    camera = Camera("PINHOLE", 1280, 960, (1000.0, 1000.0, 640.0, 480.0))
    half = np.zeros((480, 640), np.uint8)  # a shipped XFeat graph size
    square = np.zeros((640, 640), np.uint8)
    for extractor in (SiftExtractor(FeaturesConfig()), XFeatExtractor(FeaturesConfig(kind="xfeat"), RetrievalConfig(providers=["cpu"]))):
        features = extractor(half, camera)
        assert (features.camera.width, features.camera.height) == (640, 480)
        assert features.camera.params[0] == pytest.approx(500.0)
        with pytest.raises(ValueError, match="frame is 640x640, the intrinsics are for 1280x960: the aspect ratios differ"):
            extractor(square, camera)
