"""SIFT's contrast threshold per call (hierloc.features.sift): a stream's tracked frames run
``stream.contrast_threshold``, the frames with the hierarchy ``features.contrast_threshold``, a
map ``build.contrast_threshold`` (issue 31)."""

from __future__ import annotations

import numpy as np

from hierloc.config import FeaturesConfig, load_profile
from hierloc.features import SiftExtractor


def _texture(seed: int = 0) -> np.ndarray:
    # smooth blobs of every contrast: a lower threshold keeps the faint ones too
    rng = np.random.default_rng(seed)
    import cv2

    image = rng.normal(0.0, 1.0, (240, 320)).astype(np.float32)
    image = cv2.GaussianBlur(image, (0, 0), 3.0)
    image = (image - image.min()) / (image.max() - image.min())
    return (image * 255).astype(np.uint8)


def test_a_call_contrast_overrides_the_config_for_that_call_only():
    image = _texture()
    extractor = SiftExtractor(FeaturesConfig(contrast_threshold=0.04, max_keypoints=5000))
    plain = extractor(image)
    faint = extractor(image, contrast_threshold=0.01)
    assert len(faint) > len(plain) > 0  # the lower threshold finds more
    # the same as an extractor configured so, keypoint for keypoint
    np.testing.assert_array_equal(
        faint.keypoints, SiftExtractor(FeaturesConfig(contrast_threshold=0.01, max_keypoints=5000))(image).keypoints
    )
    again = extractor(image)  # the next call without one: the config's again
    np.testing.assert_array_equal(again.keypoints, plain.keypoints)
    assert len(extractor(np.zeros((64, 64), np.uint8), contrast_threshold=0.01)) == 0  # a blank image: none


def test_maps_the_hierarchy_and_tracked_frames_have_their_own_contrast():
    profile = load_profile("default")
    assert profile.features.contrast_threshold == profile.build.contrast_threshold == profile.stream.contrast_threshold == 0.02
    # per frame at 0.03: the map's features stay at build.contrast_threshold
    faster = profile.replace(features={"contrast_threshold": 0.03})
    assert faster.features.contrast_threshold == 0.03 and faster.map_features().contrast_threshold == 0.02
    # build.contrast_threshold None: the queries' (features') value; build.resize_max too
    other = faster.replace(build={"contrast_threshold": None, "resize_max": 320})
    assert other.map_features().contrast_threshold == 0.03 and other.map_features().resize_max == 320
    assert other.map_features().max_keypoints == profile.features.max_keypoints
