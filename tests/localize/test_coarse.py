"""The global search's int8 coarse codes (hierloc.localize.coarse): exact on a known case, within their
bound on random rows, a zero dim and an empty database."""

from __future__ import annotations

import numpy as np

from hierloc.localize.coarse import CODE_MAX, CoarseCodes


def test_codes_on_a_known_case():
    coarse = np.array([[1.0, -0.5], [0.5, 0.25], [-1.0, 0.0]], np.float32)
    codes = CoarseCodes(coarse)
    np.testing.assert_allclose(codes.scale, [1.0 / CODE_MAX, 0.5 / CODE_MAX])
    np.testing.assert_array_equal(codes.codes, [[127, -127], [64, 64], [-127, 0]])  # 63.5 and 63.5 round to even 64
    out = np.empty(3, np.float32)
    scores = codes.scores(np.array([2.0, 4.0, 9.0], np.float32), out)  # dims past the coarse ones ignored
    assert scores.shape == (3,) and scores.dtype == np.float32
    np.testing.assert_allclose(scores, [2.0 * 1.0 + 4.0 * -0.5, (2.0 * 64 + 4.0 * 0.5 * 64) / CODE_MAX, -2.0], rtol=1e-6, atol=1e-6)


def test_scores_stay_within_the_bound_of_the_float_product():
    rng = np.random.default_rng(2)
    database = rng.standard_normal((3000, 40)).astype(np.float32)
    database /= np.linalg.norm(database, axis=1, keepdims=True)
    codes = CoarseCodes(database[:, :16])
    assert codes.codes.dtype == np.int8 and codes.codes.shape == (3000, 16)
    out = np.empty(3000, np.float32)
    for query in database[:20]:
        exact = database[:, :16].astype(np.float64) @ query[:16].astype(np.float64)
        error = np.abs(codes.scores(query, out) - exact)
        assert error.max() <= codes.error_bound(query) + 1e-5
        assert error.max() > 0  # codes, not the floats
        assert len(set(np.argsort(-exact)[:100]) & set(np.argsort(-out)[:150])) >= 98  # the shortlist keeps its rows


def test_a_zero_dim_and_an_empty_database():
    coarse = np.array([[0.5, 0.0], [-0.5, 0.0]], np.float32)
    codes = CoarseCodes(coarse)
    assert codes.scale[1] == 1.0 and not codes.codes[:, 1].any()  # no division by zero
    np.testing.assert_allclose(codes.scores(np.array([1.0, 7.0], np.float32), np.empty(2, np.float32)), [0.5, -0.5], atol=1e-6)
    empty = CoarseCodes(np.zeros((0, 8), np.float32))
    assert len(empty) == 0 and empty.scores(np.ones(8, np.float32), np.empty(0, np.float32)).shape == (0,)
    empty.warm_up()
