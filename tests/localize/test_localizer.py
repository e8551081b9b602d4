"""Localizer on a rendered synthetic room (exact ground truth), and on real data when present."""

import tracemalloc

import numpy as np
import pytest
from helpers import write_manifest

from hierloc.config import load_profile
from hierloc.geometry import pose_error
from hierloc.images import to_grayscale
from hierloc.localize.localizer import Localizer, Result
from hierloc.localize.priors import oracle_prior_frames
from hierloc.map import LocalDescriptor


@pytest.fixture(scope="module")
def synthetic(build_synthetic_map):
    return build_synthetic_map()


@pytest.fixture(scope="module")
def profile():
    return load_profile("default").replace(localizer={"prior": "all"})


def test_localizes_synthetic_queries_with_oracle_prior(synthetic, profile):
    map, queries = synthetic
    localizer = Localizer(map, profile)
    localized = 0
    for image, camera, truth in queries:
        prior = oracle_prior_frames(map, truth, 5)
        result = localizer.localize(image, camera, prior_frames=prior)
        assert isinstance(result, Result)
        assert result.places_found >= 1 and result.places_tried >= 1
        np.testing.assert_array_equal(result.prior_frames, prior)
        assert set(result.timings) == {"network", "global_search", "features", "clustering", "matching", "pnp", "total"}
        if result.success:
            dt, dr = pose_error(result.world_from_camera, truth)
            assert dt < 0.05 and dr < 1.0, (dt, dr)
            np.testing.assert_allclose(result.world_from_camera @ result.camera_from_world, np.eye(4), atol=1e-9)
            assert result.num_inliers >= profile.pose.min_inliers
            assert result.reason == ""
            localized += 1
    assert localized >= 3


def test_all_prior_and_try_all_places(synthetic, profile):
    map, queries = synthetic
    # The loops over the paper's places (connected components of the prior frames): grown places
    # would take in the frames between the two below (test_grown_places_localize_...).
    profile = profile.replace(localizer={"places": "paper"})
    image, camera, truth = queries[0]
    first = Localizer(map, profile.replace(localizer={"place_loop": "first"})).localize(image, camera)
    best = Localizer(map, profile.replace(localizer={"place_loop": "best"})).localize(image, camera)
    assert first.success and best.success
    assert len(first.prior_frames) == map.num_keyframes
    assert best.places_tried == best.places_found >= first.places_tried
    assert pose_error(best.world_from_camera, truth)[0] < 0.05
    # Two keyframes on opposite sides of the room share no point: two places. The first place
    # (the frame facing the query) localizes; try-all tries both.
    facing = int(oracle_prior_frames(map, truth, 1)[0])
    opposite = (facing + map.num_keyframes // 2) % map.num_keyframes
    prior = np.array([facing, opposite], np.int32)
    first = Localizer(map, profile.replace(localizer={"place_loop": "first"})).localize(image, camera, prior_frames=prior)
    best = Localizer(map, profile.replace(localizer={"place_loop": "best"})).localize(image, camera, prior_frames=prior)
    assert first.places_found == best.places_found == 2
    # Places are ordered by size, so the facing frame's place may come second: the loop goes on
    # past a place that fails and stops at the one that localizes.
    assert first.success and first.place_frames.tolist() == [facing]
    assert first.places_tried == first.place + 1
    assert best.success and best.places_tried == 2
    assert best.num_inliers >= first.num_inliers * 0.9  # RANSAC is random; same place wins


def test_failure_is_a_result(synthetic, profile):
    map, queries = synthetic
    localizer = Localizer(map, profile)
    noise = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
    result = localizer.localize(noise, queries[0][1])
    assert not result.success and result.reason and result.world_from_camera is None
    blank = np.zeros((480, 640), np.uint8)
    result = localizer.localize(blank, queries[0][1])
    assert not result.success and "keypoints" in result.reason
    result = localizer.localize(queries[0][0], queries[0][1], prior_frames=np.zeros(0, np.int32))
    assert not result.success and result.places_found == 0
    assert result.to_dict()["success"] is False
    with pytest.raises(ValueError, match="oracle"):
        Localizer(map, profile.replace(localizer={"prior": "oracle"})).localize(blank, queries[0][1])


@pytest.mark.slow
@pytest.mark.parametrize("epsilon", [0.0, 3.0])  # exact path, and FLANN's for the 18k-point place
def test_steady_state_allocates_no_large_arrays(synthetic, profile, epsilon):
    map, queries = synthetic
    # 1,000 keypoints and a 4-frame prior keep 50 frames under tracemalloc quick; the 4 frames
    # still make an ~9k-point place (above 100 x 64 checks, the ratio test's crossover: epsilon 3
    # takes the FLANN path). The mutual check's FLANN path has its own test (test_matching.py).
    rule = "mutual" if epsilon == 0 else "ratio"
    matching = {"epsilon": epsilon, "rule": rule, "exact_points_per_check": 100}
    localizer = Localizer(map, profile.replace(matching=matching, features={"max_keypoints": 1000}))
    image, camera, truth = queries[0]
    gray = to_grayscale(image)
    prior = oracle_prior_frames(map, truth, 4)
    for _ in range(3):
        localizer.localize(gray, camera, prior_frames=prior)
    tracemalloc.start()
    baseline, _ = tracemalloc.get_traced_memory()
    peaks = []
    for _ in range(50 if epsilon == 0 else 10):
        tracemalloc.reset_peak()
        start, _ = tracemalloc.get_traced_memory()
        result = localizer.localize(gray, camera, prior_frames=prior)
        _, peak = tracemalloc.get_traced_memory()
        peaks.append(peak - start)
        del result
    end, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert result_ok(localizer, gray, camera, prior)
    assert localizer.matcher.last_method == ("exact" if epsilon == 0 else "flann")
    # What a frame allocates is SIFT's own output (2,000 x 128 descriptors, keypoints: ~0.5 MB)
    # and small per-match arrays; the buffers sized for max_place_points (the place's
    # descriptors: 2.4 MB here, the 32 MB BLAS block) are never allocated again.
    assert max(peaks) < 1_000_000, max(peaks)
    assert end - baseline < 200_000, end - baseline  # nothing accumulates frame after frame


def result_ok(localizer, gray, camera, prior):
    return localizer.localize(gray, camera, prior_frames=prior).success


def test_profiler_accumulates(synthetic, profile):
    map, queries = synthetic
    localizer = Localizer(map, profile)
    for image, camera, truth in queries:
        localizer.localize(image, camera, prior_frames=oracle_prior_frames(map, truth, 3))
    stats = localizer.profiler.stats()
    assert localizer.profiler.num_frames == len(queries)
    assert stats["total"]["p50"] >= stats["features"]["p50"] > 0


def _governed(profile, budget_ms, **localizer):
    import dataclasses

    from helpers import device

    return profile.replace(
        governor={"enabled": True, "frame_budget_ms": budget_ms, "min_frames": 1}, device=dataclasses.asdict(device()), localizer=localizer
    )


def test_governor_setting_is_used_and_recorded(synthetic, profile):
    map, queries = synthetic
    image, camera, _ = queries[0]
    localizer = Localizer(map, _governed(profile, 1.0), warm_up=False)  # nothing fits: the cheapest
    result = localizer.localize(image, camera)
    assert result.setting == {
        "num_prior_frames": 5,
        "epsilon": 9.0,
        "resize_max": 320,
        "max_keypoints": 1000,
        "max_places": 1,
        "pose_iterations": 1000,
        "prior_overlap": False,
    }
    assert result.to_dict()["setting"] == result.setting and "total" in result.to_dict()["timings_ms"]
    assert result.epsilon == 9.0 and 0 < result.num_keypoints <= 1000
    assert result.places_tried <= 1
    free = Localizer(map, profile).localize(image, camera)
    assert free.setting["resize_max"] == 640 and free.num_keypoints > result.num_keypoints


def test_in_frame_deadline_stops_the_place_loop(synthetic, profile):
    map, queries = synthetic
    image, camera, truth = queries[0]
    facing = int(oracle_prior_frames(map, truth, 1)[0])
    prior = np.array([facing, (facing + map.num_keyframes // 2) % map.num_keyframes], np.int32)
    every = _governed(profile, 500.0, place_loop="best")
    open_loop = Localizer(map, every.replace(governor={"deadline": False})).localize(image, camera, prior_frames=prior)
    assert open_loop.places_found == 2 and open_loop.places_tried == 2
    ticks = iter(np.arange(0.0, 1000.0, 1.0))  # each look at the clock: one more second gone
    localizer = Localizer(map, every, clock=lambda: float(next(ticks)))
    result = localizer.localize(image, camera, prior_frames=prior)
    assert result.places_found == 2 and result.places_tried == 1  # the second place could not fit


def test_map_built_with_other_feature_settings_is_refused(synthetic, profile):
    map, _ = synthetic
    sift = map.with_arrays()
    sift.descriptor = LocalDescriptor("sift")
    with pytest.raises(ValueError) as error:
        Localizer(sift, profile.replace(features={"root_sift": True}))
    Localizer(sift, profile.replace(features={"root_sift": False}))  # the map's own setting is accepted
    message = str(error.value)
    assert "features.root_sift = False" in message and "features.root_sift = True" in message


# --- place loop, acceptance test, deadline (issue 8) ---------------------------------------------
def test_acceptance_ratio_rejects_a_pose_with_little_support(synthetic, profile):
    map, queries = synthetic
    image, camera, truth = queries[0]
    prior = oracle_prior_frames(map, truth, 5)
    plain = Localizer(map, profile).localize(image, camera, prior_frames=prior)
    assert plain.success
    ratio = plain.num_inliers / plain.num_matches
    strict = profile.replace(localizer={"accept_min_inlier_ratio": min(1.0, ratio * 1.5 + 0.01)})
    result = Localizer(map, strict).localize(image, camera, prior_frames=prior)
    assert not result.success
    assert "matches (<" in result.reason or "rejected" in result.reason


@pytest.mark.parametrize("loop", ["first", "best", "pooled"])
def test_place_loops_localize(synthetic, profile, loop):
    map, queries = synthetic
    profile = profile.replace(localizer={"places": "paper"})  # as test_all_prior_and_try_all_places
    image, camera, truth = queries[0]
    facing = int(oracle_prior_frames(map, truth, 1)[0])
    opposite = (facing + map.num_keyframes // 2) % map.num_keyframes
    prior = np.array([facing, opposite], np.int32)
    result = Localizer(map, profile.replace(localizer={"place_loop": loop})).localize(image, camera, prior_frames=prior)
    assert result.success and result.places_found == 2
    assert pose_error(result.world_from_camera, truth)[0] < 0.05
    if loop == "pooled":  # one PnP over both places' matches
        assert result.places_tried == 2 and sorted(result.place_frames.tolist()) == sorted(prior.tolist())
    if loop == "best":
        assert result.places_tried == 2


def test_deadline_stops_the_place_loop(synthetic, profile):
    map, queries = synthetic
    image, camera, truth = queries[0]
    facing = int(oracle_prior_frames(map, truth, 1)[0])
    opposite = (facing + map.num_keyframes // 2) % map.num_keyframes
    prior = np.array([opposite, facing], np.int32)
    now = [0.0]
    best = profile.replace(localizer={"place_loop": "best"})
    localizer = Localizer(map, best, clock=lambda: now[0])
    result = localizer.localize(image, camera, prior_frames=prior, deadline=1.0)  # not reached
    assert result.places_tried == 2
    result = localizer.localize(image, camera, prior_frames=prior, deadline=-1.0)  # already passed
    assert result.places_tried == 1
    # the same as trying only the first place: its pose, or its failure and why the search stopped
    single = Localizer(map, best.replace(localizer={"max_places": 1}), clock=lambda: now[0]).localize(image, camera, prior_frames=prior)
    assert single.places_tried == 1 and result.success == single.success
    if single.success:
        np.testing.assert_allclose(result.world_from_camera, single.world_from_camera)
    else:
        assert "deadline passed after 1 place(s)" in result.reason


def test_map_descriptor_checks(synthetic, profile):
    map, _ = synthetic
    with pytest.raises(ValueError, match="rebuild"):
        Localizer(map.with_arrays(), profile.replace(features={"root_sift": not profile.features.root_sift}))
    from hierloc.map import Map

    plain = Map(
        map.keyframe_names,
        map.cameras,
        {k: v for k, v in map.arrays.items() if k != "keyframe_obs_descriptor"},
        metadata=dict(map.metadata),
        descriptor=map.descriptor,
    )
    with pytest.raises(ValueError, match="keyframe_obs_descriptor.*rebuild"):
        Localizer(plain, profile.replace(matching={"descriptors": "observations"}))


def test_an_old_sift_map_is_refused_by_the_rootsift_default(synthetic, profile, tmp_path):
    map, _ = synthetic
    import json

    from hierloc.map import MANIFEST, Map

    path = map.with_arrays().save(tmp_path / "old")
    manifest = json.loads((path / MANIFEST).read_text())
    manifest.update(format_version=1, local_descriptor={"kind": "sift"})  # what a map saved before issue 8 records
    write_manifest(path, manifest)

    with pytest.raises(ValueError, match="holds sift descriptors.*rebuild"):
        Localizer(Map.load(path), profile.replace(features={"root_sift": True}))
    Localizer(Map.load(path), profile.replace(features={"root_sift": False}, matching={"descriptors": "medoid"}))


def test_prior_overlap_uses_the_previous_frames_prior(synthetic, profile):
    from hierloc.config import GovernorSetting

    map, queries = synthetic

    class Source:  # the n-th network call returns keyframe n, and records the frame it saw
        def __init__(self):
            self.seen = []
            self.last_timings = {"network": 1.0, "global_search": 0.5}

        def prior_frames(self, gray, num):
            self.seen.append(int(gray[::8, ::8].sum()))
            return np.array([len(self.seen) - 1], np.int32)

    source = Source()
    localizer = Localizer(map, profile.replace(localizer={"prior": "retrieval"}), prior_source=source)
    overlap = GovernorSetting(prior_overlap=True)
    images = [queries[i][0] for i in (0, 1, 2)]
    results = [localizer.localize(image, queries[0][1], setting=overlap) for image in images]
    # frame 0 runs its own network call (beside SIFT); frame k uses frame k-1's, and starts its own
    assert [r.prior_frames.tolist() for r in results] == [[0], [0], [1]]
    assert source.seen == [int(to_grayscale(i)[::8, ::8].sum()) for i in images]
    assert results[1].timings["network"] == results[2].timings["network"] == 0.0
    assert results[2].timings["global_search"] == 0.5  # the network ran beside the previous frame
    assert results[0].timings["network"] == 1.0
    # back to the plain setting: the leftover job is drained, the frame runs its own network call
    plain = localizer.localize(images[0], queries[0][1], setting=GovernorSetting())
    assert plain.prior_frames.tolist() == [3] and len(source.seen) == 4


def test_blas_threads_follow_the_network_beside_the_features(profile):
    """matching.blas_threads 0 (auto): one BLAS thread when the network runs beside the local
    features (OpenBLAS's spinning idle workers stole their cores), the library's default otherwise;
    a number is applied as it is. Process-wide, like cv2.setNumThreads: set by the program
    (configure_threads), never by building a Localizer; restored afterwards."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from hierloc.threads import configure_threads, usable_cores

    def blas_threads():
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    original = threadpool_limits(limits=None)  # records the current limits, changes nothing
    try:
        if not blas_threads():
            pytest.skip("numpy is not linked to a BLAS threadpoolctl knows")
        threadpool_limits(2, user_api="blas")
        assert configure_threads(profile.replace(localizer={"prior": "oracle"}))["blas"] == 0
        assert blas_threads() == {2}  # nothing runs beside: untouched
        configure_threads(profile.replace(localizer={"prior": "retrieval", "concurrent": False}))
        assert blas_threads() == {2}
        assert configure_threads(profile.replace(localizer={"prior": "retrieval", "concurrent": True})) == {
            "opencv": usable_cores(),
            "blas": 1,
            "allocator": True,
        }
        assert blas_threads() == {1}
        configure_threads(profile.replace(localizer={"prior": "oracle"}, matching={"blas_threads": 2}))
        assert blas_threads() == {2}
    finally:
        original.restore_original_limits()


def test_direct_matching_is_a_rung_taken_only_when_it_fits(synthetic, profile):
    """localizer.fallback: direct matches every map point once every place failed (records say
    which path gave the pose), only when the budget predicts it fits; direct_max_points goes there
    first, with no prior and no places."""
    map, queries = synthetic
    image, camera, truth = queries[0]
    profile = profile.replace(localizer={"places": "paper"})  # a grown place would reach the right keyframes
    facing = int(oracle_prior_frames(map, truth, 1)[0])
    wrong = np.array([(facing + map.num_keyframes // 2) % map.num_keyframes], np.int32)  # sees none of it
    plain = Localizer(map, profile).localize(image, camera, prior_frames=wrong)
    assert not plain.success and plain.path == "" and plain.places_tried == 1
    direct = Localizer(map, profile.replace(localizer={"fallback": "direct"})).localize(image, camera, prior_frames=wrong)
    assert direct.success and direct.path == "direct" and direct.place == -1 and direct.places_tried == 2
    assert pose_error(direct.world_from_camera, truth)[0] < 0.05
    assert [t.points for t in direct.trials][1] == map.num_points and direct.to_dict()["path"] == "direct"
    good = Localizer(map, profile.replace(localizer={"fallback": "direct"})).localize(
        image, camera, prior_frames=np.array([facing], np.int32)
    )
    assert good.success and good.path == "places" and len(good.trials) == 1  # a place gave it: no fallback
    # the governor's cost model decides (a frozen clock: only the prediction can say no)
    fits = Localizer(map, _governed(profile, 500.0, fallback="direct"), clock=lambda: 0.0).localize(image, camera, prior_frames=wrong)
    assert fits.success and fits.path == "direct"
    tight = Localizer(map, _governed(profile, 10.0, fallback="direct"), clock=lambda: 0.0).localize(image, camera, prior_frames=wrong)
    assert not tight.success and "direct fallback: matching every point cannot fit in the budget" in tight.reason
    assert len(tight.trials) == 1
    # a small map is matched whole at once: no network, no places
    first = Localizer(map, profile.replace(localizer={"prior": "retrieval", "direct_max_points": map.num_points}), prior_source=_Never())
    result = first.localize(image, camera)
    assert result.success and result.path == "direct" and result.places_found == 0 and len(result.prior_frames) == 0


class _Never:
    """A prior source that must not be asked (direct first)."""

    last_timings: dict = {}

    def prior_frames(self, gray, num):
        raise AssertionError("the prior was asked for although the map is matched whole")


def test_direct_rung_needs_medoid_descriptors(profile):
    from hierloc.config import ProfileError

    with pytest.raises(ProfileError, match="fallback: direct and direct_max_points match the points' medoid descriptors"):
        profile.replace(localizer={"fallback": "direct"}, matching={"descriptors": "observations"})
    with pytest.raises(ProfileError, match="fallback: must be one of none, direct"):
        profile.replace(localizer={"fallback": "always"})


@pytest.mark.parametrize("loop", ["first", "pooled"])
def test_grown_places_localize_and_report_their_points(synthetic, profile, loop):
    map, queries = synthetic
    image, camera, truth = queries[0]
    prior = oracle_prior_frames(map, truth, 1)
    paper = Localizer(map, profile.replace(localizer={"place_loop": loop, "places": "paper"})).localize(image, camera, prior_frames=prior)
    assert paper.place_points == [len(map.keyframe_points(int(prior[0])))]
    grown_profile = profile.replace(localizer={"place_loop": loop, "places": "grown", "place_min_shared": 3, "place_max_keyframes": 4})
    grown = Localizer(map, grown_profile).localize(image, camera, prior_frames=prior)
    assert grown.success and pose_error(grown.world_from_camera, truth)[0] < 0.05
    assert grown.place_points[0] > paper.place_points[0]
    assert grown.to_dict()["place_points"] == grown.place_points
    assert grown.place_frames[0] == prior[0] and 1 < len(grown.place_frames) <= 4
    np.testing.assert_array_equal(grown.prior_frames, prior)


def test_diverse_prior_asks_the_source_for_candidates(synthetic, profile):
    map, queries = synthetic
    image, camera, truth = queries[0]

    class Source:
        asked = []

        def prior_frames(self, gray, num):
            self.asked.append(num)
            return oracle_prior_frames(map, truth, num)

    source = Source()
    config = {"prior": "retrieval", "places": "grown", "prior_candidates": 12, "prior_min_new_points": 0.2, "concurrent": False}
    localizer = Localizer(map, profile.replace(localizer=config, retrieval={"num_prior_frames": 3}), prior_source=source)
    result = localizer.localize(image, camera)
    assert source.asked == [12]
    assert result.success and len(result.prior_frames) == 3 and result.prior_frames[0] == oracle_prior_frames(map, truth, 1)[0]
    assert set(result.prior_frames.tolist()) <= set(oracle_prior_frames(map, truth, 12).tolist())


def test_a_frame_searched_twice_extracts_its_features_once(synthetic, profile):
    """front -> search with a wrong prior -> reprior (the same features) -> search -> finish: one
    extraction, one profiler frame holding both searches (issue 31: a relocalized frame)."""
    map, queries = synthetic
    localizer = Localizer(map, profile)
    calls = []
    extract = localizer.extractor

    class Counting:
        def __getattr__(self, name):
            return getattr(extract, name)

        def __call__(self, *args, **kwargs):
            calls.append(1)
            return extract(*args, **kwargs)

    localizer.extractor = Counting()
    image, camera, truth = queries[0]
    right = oracle_prior_frames(map, truth, 5)
    wrong = np.setdiff1d(np.arange(map.num_keyframes, dtype=np.int32), oracle_prior_frames(map, truth, map.num_keyframes // 2))[:2]
    frames_before = localizer.profiler.num_frames
    front = localizer.front(image, camera, wrong)
    first = localizer.search_places(front)
    again = localizer.reprior(front, right)
    assert again.features is front.features and len(calls) == 1
    np.testing.assert_array_equal(again.prior, right)
    result = localizer.finish(again, localizer.search_places(again))
    assert len(calls) == 1 and localizer.profiler.num_frames == frames_before + 1
    assert result.success and (first.estimate is None or first.estimate.num_inliers < result.num_inliers)
    assert result.timings["matching"] > 0 and result.timings["total"] >= result.timings["features"]
    # localize() is the same composition
    plain = localizer.localize(image, camera, prior_frames=right)
    assert len(calls) == 2 and plain.success and abs(plain.num_inliers - result.num_inliers) <= 0.1 * plain.num_inliers
