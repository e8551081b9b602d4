"""hierloc-bench map-scale's padding (issue 29): the real map first, unchanged, then far synthetic keyframes."""

from __future__ import annotations

import numpy as np
from helpers import small_map

from hierloc.bench.map_scale import PADDING_POINTS, padded_map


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
