import numpy as np
import pytest

from hierloc.config import PoseConfig
from hierloc.geometry import Camera, invert_pose, pose_error, pose_matrix, project, qvec_to_rotmat
from hierloc.localize.pose import estimate_pose

CAMERA = Camera.from_string("PINHOLE 640 480 500 510 320.5 240.5")


def scene(rng, num, outlier_ratio, camera=CAMERA):
    world_from_camera = pose_matrix(qvec_to_rotmat(rng.normal(size=4)), rng.normal(size=3))
    points_camera = np.stack([rng.uniform(-2, 2, num), rng.uniform(-1.5, 1.5, num), rng.uniform(3, 8, num)], axis=1)
    points_world = points_camera @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    pixels, _ = project(invert_pose(world_from_camera), camera.K, points_world)
    pixels += rng.normal(scale=0.5, size=pixels.shape)
    outliers = rng.random(num) < outlier_ratio
    pixels[outliers] = rng.uniform([0, 0], [640, 480], size=(outliers.sum(), 2))
    return world_from_camera, pixels, points_world, ~outliers


@pytest.mark.parametrize("solver", ["p3p", "magsac", "usac"])
def test_recovers_pose_with_outliers(solver):
    rng = np.random.default_rng(0)
    truth, pixels, points, inlier_mask = scene(rng, 300, 0.5)
    estimate = estimate_pose(pixels, points, CAMERA, PoseConfig(solver=solver))
    assert estimate.success, estimate.reason
    dt, dr = pose_error(estimate.world_from_camera, truth)
    assert dt < 0.05 and dr < 0.5
    np.testing.assert_allclose(estimate.camera_from_world @ estimate.world_from_camera, np.eye(4), atol=1e-9)
    assert estimate.num_inliers == len(estimate.inliers)
    # Inliers are (nearly) the true ones.
    assert inlier_mask[estimate.inliers].mean() > 0.97
    assert estimate.num_inliers > 0.8 * inlier_mask.sum()


def test_exact_on_noise_free_case():
    rng = np.random.default_rng(1)
    truth, pixels, points, _ = scene(rng, 50, 0.0)
    pixels, _ = project(invert_pose(truth), CAMERA.K, points)
    estimate = estimate_pose(pixels, points, CAMERA, PoseConfig())
    dt, dr = pose_error(estimate.world_from_camera, truth)
    assert dt < 1e-6 and dr < 1e-5
    assert estimate.num_inliers == 50


def test_pure_outliers_and_too_few_fail_cleanly():
    rng = np.random.default_rng(2)
    pixels = rng.uniform([0, 0], [640, 480], size=(200, 2))
    points = rng.normal(size=(200, 3)) + [0, 0, 5]
    estimate = estimate_pose(pixels, points, CAMERA, PoseConfig())
    assert not estimate.success and estimate.reason
    estimate = estimate_pose(pixels[:5], points[:5], CAMERA, PoseConfig())
    assert not estimate.success and "too few" in estimate.reason
    estimate = estimate_pose(np.zeros((0, 2)), np.zeros((0, 3)), CAMERA, PoseConfig())
    assert not estimate.success and estimate.inliers.shape == (0,)
    with pytest.raises(ValueError):
        estimate_pose(pixels[:5], points[:6], CAMERA, PoseConfig())


def test_distortion_is_used():
    rng = np.random.default_rng(3)
    camera = Camera("OPENCV", 640, 480, (500, 510, 320.5, 240.5, -0.2, 0.05, 0.001, -0.001))
    truth, _, points, _ = scene(rng, 120, 0.0)
    import cv2

    R = invert_pose(truth)
    rvec, _ = cv2.Rodrigues(R[:3, :3])
    pixels, _ = cv2.projectPoints(points, rvec, R[:3, 3], camera.K, camera.distortion)
    estimate = estimate_pose(pixels.reshape(-1, 2), points, camera, PoseConfig())
    dt, dr = pose_error(estimate.world_from_camera, truth)
    assert dt < 1e-4 and dr < 1e-3


# --- usac: PROSAC order, iteration and time caps (issue 8) ----------------------------------------
class FakeClock:
    """Advances ``step`` seconds every time it is read."""

    def __init__(self, step=0.001):
        self.now, self.step, self.reads = 0.0, step, 0

    def __call__(self):
        self.reads += 1
        self.now += self.step
        return self.now


def test_required_iterations_bound():
    from hierloc.localize.pose import required_iterations

    # log(1 - 0.99) / log(1 - 0.5^3) = 34.5
    assert required_iterations(0.5, 0.99) == pytest.approx(np.log(0.01) / np.log(1 - 0.125))
    assert required_iterations(1.0, 0.99) == 1.0
    assert required_iterations(0.0, 0.99) == np.inf


def test_prosac_uses_the_quality_order():
    # 90 % outliers and 30 iterations: sampled best-first, the true matches come first and the
    # pose is found; with the order reversed the same budget finds nothing.
    found_good = found_reversed = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        truth, pixels, points, inlier_mask = scene(rng, 400, 0.9)
        quality = np.where(inlier_mask, 0.1, 0.9) + rng.random(400) * 0.01
        config = PoseConfig(solver="usac", iterations=30, round_iterations=30)
        good = estimate_pose(pixels, points, CAMERA, config, quality=quality)
        reversed_ = estimate_pose(pixels, points, CAMERA, config, quality=1.0 - quality)
        found_good += good.success
        found_reversed += reversed_.success
        if good.success:
            # Inliers come back as indices into the caller's (unsorted) matches.
            assert inlier_mask[good.inliers].mean() > 0.95
            assert pose_error(good.world_from_camera, truth)[0] < 0.05
    assert found_good == 6
    assert found_reversed == 0


def test_usac_iteration_cap_on_a_hopeless_place():
    rng = np.random.default_rng(3)
    _, pixels, points, _ = scene(rng, 200, 1.0)  # no true match at all
    config = PoseConfig(solver="usac", iterations=500, round_iterations=100)
    estimate = estimate_pose(pixels, points, CAMERA, config, clock=FakeClock(0.0))
    assert not estimate.success
    assert estimate.iterations == 500 and estimate.rounds == 5


def test_usac_time_cap_and_deadline_with_an_injected_clock():
    rng = np.random.default_rng(4)
    _, pixels, points, _ = scene(rng, 200, 1.0)
    config = PoseConfig(solver="usac", iterations=10_000, round_iterations=50, max_time_ms=2.5)
    clock = FakeClock(0.001)  # 1 ms per read: the start, then once after every round
    estimate = estimate_pose(pixels, points, CAMERA, config, clock=clock)
    assert estimate.rounds == 3 and estimate.iterations == 150  # 1, 2, 3 ms: the third passes 2.5 ms
    # A deadline already passed stops after the first round (a round always runs).
    clock = FakeClock(0.001)
    estimate = estimate_pose(pixels, points, CAMERA, replace_config(config, max_time_ms=0.0), clock=clock, deadline=0.0)
    assert estimate.rounds == 1


def test_usac_stops_when_confident():
    rng = np.random.default_rng(5)
    _, pixels, points, _ = scene(rng, 300, 0.3)
    config = PoseConfig(solver="usac", iterations=10_000, round_iterations=100)
    estimate = estimate_pose(pixels, points, CAMERA, config, clock=FakeClock(0.0))
    assert estimate.success and estimate.rounds == 1  # 70 % inliers: ~24 iterations suffice


def replace_config(config, **changes):
    from dataclasses import replace

    return replace(config, **changes)


def test_acceptance_test_values():
    from hierloc.config import LocalizerConfig
    from hierloc.localize.pose import accepted

    config = LocalizerConfig(accept_min_inliers=12, accept_min_inlier_ratio=0.25)
    assert accepted(12, 48, config)  # exactly at both bounds
    assert not accepted(11, 20, config)  # too few inliers
    assert not accepted(12, 49, config)  # 12 / 49 < 0.25
    assert not accepted(12, 0, config)
    assert accepted(100, 100, LocalizerConfig(accept_min_inlier_ratio=1.0))
