"""hierloc map prune (issue 29): points in view of a later session but never matched go, matched ones stay."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hierloc.geometry import Camera

CAMERA = "PINHOLE 640 480 1520.4 1525.9 302.82 247.37"  # templering's


@pytest.fixture(scope="module")
def session(dataset, templering_map):
    from hierloc.build.update import localize_session
    from hierloc.map import Map
    from hierloc.stream.replay import replay_profile

    root = dataset("templering")
    names = [line.split()[0] for line in (root / "queries_with_intrinsics.txt").read_text().splitlines() if line.strip()][:8]
    profile = replay_profile("default", "all", None).replace(stream={"enabled": False})
    base = Map.load(templering_map)
    outcomes = localize_session(base, profile, [(n, root / "images" / n) for n in names], Camera.from_string(CAMERA), False)
    return base, outcomes


def test_prune_keeps_matched_points_and_drops_unmatched_ones_in_view(session):
    from hierloc.build.prune import prune_map

    base, outcomes = session
    matched = np.unique(np.concatenate([o.point_ids for o in outcomes if o.success]))
    pruned, report, kept = prune_map(base, outcomes, min_views=2, min_inliers=50)
    assert report["frames_used"] >= 6 and report["points_in_view_never_matched"] > 0
    assert pruned.num_points < base.num_points and report["points_dropped"] == base.num_points - pruned.num_points
    assert np.isin(matched, kept).all()  # every matched point stays ...
    assert np.array_equal(np.asarray(pruned.points_xyz), np.asarray(base.points_xyz)[kept])  # ... as it was
    assert np.array_equal(np.asarray(pruned.points_word), np.asarray(base.points_word)[kept])  # in its word
    # a higher bar drops fewer; a bar no point reaches drops none
    assert prune_map(base, outcomes, min_views=4)[1]["points_dropped"] < report["points_dropped"]
    assert prune_map(base, outcomes, min_views=1000)[0].num_points == base.num_points
    assert pruned.metadata["prunes"][-1]["min_views"] == 2


def test_prune_drops_redundant_keyframes_only_when_asked(session):
    from hierloc.build.prune import REDUNDANT_OBSERVERS, prune_map

    base, outcomes = session
    assert prune_map(base, outcomes, min_views=1000)[1]["keyframes_dropped"] == []
    pruned, report, _ = prune_map(base, outcomes, min_views=1000, redundant=0.2)
    dropped = report["keyframes_dropped"]
    assert dropped and pruned.num_keyframes == base.num_keyframes - len(dropped)
    assert not set(dropped) & set(pruned.keyframe_names)
    # what a dropped keyframe saw is still seen: each of its remaining points by >= 2 keyframes
    assert (pruned.track_lengths() >= 2).all() and REDUNDANT_OBSERVERS == 3


def test_a_session_that_localized_no_frame_is_refused_unless_only_the_culling_is_asked(session):
    from hierloc.build.prune import prune_map

    base, outcomes = session
    with pytest.raises(ValueError, match="no frame of later.*8 frames.*nothing to judge"):
        prune_map(base, outcomes, min_inliers=100_000, source="later")  # no frame reaches the bar: none used
    pruned, report, _ = prune_map(base, outcomes, min_views=1000, redundant=0.2, min_inliers=100_000)
    assert report["frames_used"] == 0 and report["keyframes_dropped"] and pruned.num_points <= base.num_points
    with pytest.raises(ValueError, match="the session"):
        prune_map(base, [], min_inliers=50)
    bad = [replace(o, success=False, reason="bad image: 64x48, the camera says 640x480") for o in outcomes]
    with pytest.raises(ValueError, match="not localized: bad image: 64x48, the camera says 640x480: 8 frames"):
        prune_map(base, bad, source="later")
