import numpy as np
import pytest

from hierloc.geometry import (
    Camera,
    invert_pose,
    pose_error,
    pose_from_qt,
    pose_to_qt,
    project,
    qvec_to_rotmat,
    rotmat_to_qvec,
)


def test_quaternion_known_value_and_round_trip():
    # 90 degrees about z: x -> y.
    R = qvec_to_rotmat([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        q = q / np.linalg.norm(q) * np.sign(q[0])
        np.testing.assert_allclose(rotmat_to_qvec(qvec_to_rotmat(q)), q, atol=1e-9)


def test_invert_pose_and_error():
    T = pose_from_qt([0.9, 0.1, -0.3, 0.2], [1.0, -2.0, 0.5])
    np.testing.assert_allclose(T @ invert_pose(T), np.eye(4), atol=1e-12)
    q, t = pose_to_qt(T)
    np.testing.assert_allclose(pose_from_qt(q, t), T, atol=1e-12)
    assert pose_error(T, T) == pytest.approx((0.0, 0.0), abs=1e-6)
    shifted = T.copy()
    shifted[:3, 3] += [0.3, 0.4, 0.0]
    assert pose_error(shifted, T)[0] == pytest.approx(0.5)


def test_projection_uses_colmap_pixel_centres():
    camera = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    pixels, depth = project(np.eye(4), camera.K, np.array([[0.0, 0.0, 2.0], [0.2, -0.1, 1.0]]))
    np.testing.assert_allclose(pixels, [[320.0, 240.0], [420.0, 190.0]])
    np.testing.assert_allclose(depth, [2.0, 1.0])
    assert project(np.eye(4), camera.K, np.zeros((0, 3)))[0].shape == (0, 2)


def test_camera_scaling_and_parsing():
    camera = Camera.from_string("PINHOLE 1024 683 800 801 512 341.5")
    half = camera.scaled(0.5)
    assert (half.width, half.height) == (512, 342)
    np.testing.assert_allclose(half.K, [[400, 0, 256], [0, 400.5, 170.75], [0, 0, 1]])
    assert Camera.from_string(camera.to_string()) == camera
    with pytest.raises(ValueError, match="takes 4 parameters"):
        Camera("PINHOLE", 640, 480, (1.0, 2.0))
    with pytest.raises(ValueError, match="unsupported camera model"):
        Camera.from_string("FISHEYE 640 480 1 2 3 4")
