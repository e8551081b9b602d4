"""The matching vocabulary carried into a map made from another (hierloc.localize.match_index.carried_vocabulary):
an update, a merge or a prune keeps the words and gives every point its word (issue 29)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from hierloc.localize.match_index import carried_vocabulary


def _map(words=None, points_word=None):
    arrays = {} if words is None else {"match_words": np.asarray(words, np.float32), "points_word": np.asarray(points_word, np.int32)}
    return SimpleNamespace(has=lambda name: name in arrays, **arrays)


def test_kept_points_keep_their_words_and_added_points_take_the_nearest():
    base = _map([[0.0, 0.0], [10.0, 10.0]], [0, 1, 1])
    carried = carried_vocabulary(base, keep_point=np.array([True, False, True]), added_descriptors=np.array([[9, 9], [1, 0]], np.uint8))
    assert carried["match_words"].dtype == np.float32 and carried["match_words"].shape == (2, 2)
    assert carried["points_word"].dtype == np.int32 and carried["points_word"].tolist() == [0, 1, 1, 0]
    assert carried_vocabulary(base)["points_word"].tolist() == [0, 1, 1]  # nothing kept out, nothing added
    assert carried_vocabulary(base, added_descriptors=np.zeros((0, 2), np.uint8))["points_word"].tolist() == [0, 1, 1]
    assert carried_vocabulary(base, keep_point=np.zeros(3, bool))["points_word"].shape == (0,)


def test_a_map_without_a_vocabulary_carries_none():
    assert carried_vocabulary(_map(), added_descriptors=np.ones((3, 2), np.uint8)) == {}
