import numpy as np
import pytest

from hierloc.config import PoseConfig
from hierloc.geometry import Camera, invert_pose, pose_error, pose_matrix, project, qvec_to_rotmat
from hierloc.pose import estimate_pose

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


@pytest.mark.parametrize("solver", ["p3p", "magsac"])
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
