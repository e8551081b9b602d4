"""RootSIFT (hierloc.features.sift.root_sift): L1-normalised, square-rooted, x512, rounded to uint8."""

from __future__ import annotations

import numpy as np

from hierloc.features.sift import root_sift


def _numpy_root_sift(descriptors):
    """The same in float32 numpy, step by step (the function's own definition before issue 31)."""
    d = descriptors.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), np.float32(1e-12))
    return np.clip(np.round(np.sqrt(d) * np.float32(512.0)), 0, 255).astype(np.uint8)


def test_root_sift_on_known_rows_random_rows_and_no_rows():
    rows = np.zeros((4, 128), np.uint8)
    rows[0, :16] = 100  # each 1/16: sqrt 1/4 x 512 = 128
    rows[1, :] = 1  # each 1/128: 45.25 -> 45
    rows[2, 0] = 7  # all the mass in one bin: 512, clipped to 255
    out = root_sift(rows)  # rows[3]: none at all stays zero
    assert out.shape == (4, 128) and out.dtype == np.uint8
    assert (out[0, :16] == 128).all() and (out[0, 16:] == 0).all()
    assert (out[1] == 45).all()
    assert out[2, 0] == 255 and (out[2, 1:] == 0).all()
    assert (out[3] == 0).all()
    rng = np.random.default_rng(0)
    random = rng.integers(0, 256, (500, 128), dtype=np.uint8)
    random[::7] = rng.integers(0, 3, (len(random[::7]), 128))  # sparse rows: large roots
    np.testing.assert_array_equal(root_sift(random), _numpy_root_sift(random))
    assert root_sift(np.zeros((0, 128), np.uint8)).shape == (0, 128)
