"""The Keyframe every builder takes (issue 27 item 6): read by name, its pose its own."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hierloc.geometry import Camera, pose_matrix
from hierloc.map import Keyframe, keyframe_list

CAMERA = Camera("PINHOLE", 160, 120, (100.0, 100.0, 80.0, 60.0))


def test_keyframe_owns_a_read_only_pose():
    pose = pose_matrix(np.eye(3), np.array([1.0, 2.0, 3.0]))
    kf = Keyframe("a.png", "images/a.png", CAMERA, pose, stamp=12)
    pose[0, 3] = 99.0  # the caller's array changes; the keyframe's does not
    assert kf.world_from_camera[0, 3] == 1.0 and not kf.world_from_camera.flags.writeable
    assert kf.world_from_camera.dtype == np.float64 and kf.path.name == "a.png" and kf.stamp == 12.0
    np.testing.assert_allclose(kf.camera_from_world[:3, 3], [-1.0, -2.0, -3.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        kf.name = "b.png"
    moved = kf.moved(np.eye(4))
    assert moved.name == kf.name and moved.path == kf.path and moved.stamp == kf.stamp
    np.testing.assert_array_equal(moved.world_from_camera, np.eye(4))


def test_keyframe_refuses_a_pose_that_is_not_4x4():
    with pytest.raises(ValueError, match="keyframe a.png: world_from_camera must be 4x4, got shape \\(3, 4\\)"):
        Keyframe("a.png", "a.png", CAMERA, np.eye(4)[:3])


def test_builders_refuse_positional_tuples():
    kf = Keyframe("a.png", "a.png", CAMERA, np.eye(4))
    assert keyframe_list(iter([kf]), "build_map") == [kf]
    with pytest.raises(TypeError, match="build_map: expected hierloc.map.Keyframe items, got tuple"):
        keyframe_list([kf, ("b.png", "b.png", CAMERA, np.eye(4))], "build_map")
