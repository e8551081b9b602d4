"""Image folders with SLAM trajectories (issue 20): TUM and KITTI readers, and maps built from them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import colmap_dataset_frames

from hierloc.build.builder import build_map
from hierloc.build.keyframes import KeyframeSelector
from hierloc.config import load_profile
from hierloc.formats.trajectory import (
    read_image_list,
    read_kitti_trajectory,
    read_tum_trajectory,
    stamp_from_name,
    trajectory_frames,
)
from hierloc.formats.tum import write_tum
from hierloc.geometry import pose_matrix, qvec_to_rotmat
from hierloc.map import Map


def test_tum_refuses_duplicates_and_stamps_going_backwards(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# stamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"t.txt:4: duplicate timestamp 2.0 \(first at .*t.txt:3\)"):
        read_tum_trajectory(path)
    path.write_text("1.0 0 0 0 0 0 0 1\n3.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"t.txt:3: stamp 2.0 is before the previous line's 3.0 \(stamps going backwards\)"):
        read_tum_trajectory(path)
    path.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0.7071068 0.7071068\n")
    poses = read_tum_trajectory(path)
    np.testing.assert_allclose(poses[1][1][:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-6)


def test_kitti_rows(tmp_path):
    path = tmp_path / "k.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 5 0 1 0 0 0 0 1 0.5\n")
    poses = read_kitti_trajectory(path)
    np.testing.assert_allclose(poses[1][:3, 3], [5, 0, 0.5])
    path.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"k.txt:1: expected 12 finite numbers"):
        read_kitti_trajectory(path)
    path.write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match=r"k.txt:1: the 3x3 part is not a rotation"):
        read_kitti_trajectory(path)


def test_stamps_from_names_and_lists(tmp_path):
    assert stamp_from_name("1305031229.528748.jpg") == pytest.approx(1305031229.528748)
    assert stamp_from_name("000001.png") == 1.0
    assert stamp_from_name("frame_a.png") is None
    path = tmp_path / "rgb.txt"
    path.write_text("# timestamp filename\n1.5 rgb/a.png\n2.5 rgb/b.png\n")
    assert read_image_list(path) == [(1.5, "rgb/a.png"), (2.5, "rgb/b.png")]
    path.write_text("2.5 rgb/a.png\n1.5 rgb/b.png\n")
    with pytest.raises(ValueError, match=r"rgb.txt:2: stamp 1.5 is not after"):
        read_image_list(path)


def test_tum_frames_interpolate_within_the_gap(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("10.00.png", "10.05.png", "11.00.png", "frame.txt"):
        (images / name).write_bytes(b"")
    write_tum(tmp_path / "t.txt", [(10.0, np.eye(4)), (10.1, pose_matrix(np.eye(3), [1.0, 0, 0])), (12.0, np.eye(4))])
    frames = trajectory_frames(images, tmp_path / "t.txt", "tum")
    assert [f.name for f in frames] == ["10.00.png", "10.05.png", "11.00.png"]
    np.testing.assert_allclose(frames[1].world_from_camera[:3, 3], [0.5, 0, 0], atol=1e-6)
    assert frames[2].world_from_camera is None and "more than --max-pose-gap" in frames[2].problem
    (images / "x.png").write_bytes(b"")
    with pytest.raises(ValueError, match=r"x.png: no stamp in the file name"):
        trajectory_frames(images, tmp_path / "t.txt", "tum")


def test_kitti_frames_pair_poses_with_images_in_name_order(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("000002.png", "000000.png", "000001.png"):
        (images / name).write_bytes(b"")
    (tmp_path / "k.txt").write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(3)))
    frames = trajectory_frames(images, tmp_path / "k.txt", "kitti")
    assert [(f.name, f.world_from_camera[0, 3]) for f in frames] == [("000000.png", 0), ("000001.png", 1), ("000002.png", 2)]
    (tmp_path / "k.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match="1 KITTI poses for 3 images"):
        trajectory_frames(images, tmp_path / "k.txt", "kitti")


def test_keyframe_selector_rules():
    selector = KeyframeSelector(min_translation=1.0, min_rotation_deg=10.0, max_gap_s=5.0)
    turned = pose_matrix(qvec_to_rotmat([np.cos(np.radians(6)), 0, np.sin(np.radians(6)), 0]), [0.2, 0, 0])  # 12 deg
    poses = [np.eye(4), pose_matrix(np.eye(3), [0.5, 0, 0]), pose_matrix(np.eye(3), [1.1, 0, 0]), turned, turned, turned]
    stamps = [0.0, 1.0, 2.0, 3.0, 4.0, 9.0]
    taken = [selector.consider(i, f"f{i}", s, T) for i, (s, T) in enumerate(zip(stamps, poses))]
    assert taken == [True, False, True, True, False, True]
    assert [d.decision for d in selector.decisions] == ["first", "near", "translation", "rotation", "near", "gap"]
    selector.skip(6, "f6", 10.0, "no pose", "no pose: after the last pose")
    record = selector.record()
    assert record["frames"] == 7 and record["keyframes"] == 4 and record["counts"]["no pose"] == 1
    every = KeyframeSelector(0.0, 0.0)
    assert all(every.consider(i, "x", float(i), np.eye(4)) for i in range(3))


@pytest.mark.slow
def test_tum_folder_map_equals_the_dataset_map(tmp_path, dataset, run_hierloc):
    """``hierloc map build --images DIR --trajectory FILE --trajectory-format tum --image-list``:
    the same keyframes and points as the builder on the dataset's COLMAP poses."""
    root = dataset("tum_rpy")
    frames = colmap_dataset_frames(root)[:32:8]  # 4 keyframes, a few degrees apart
    camera = frames[0][2]
    write_tum(tmp_path / "trajectory.txt", [(stamp_from_name(n), T) for n, T, _ in frames])
    (tmp_path / "rgb.txt").write_text("".join(f"{n[:-4]} {n}\n" for n, _, _ in frames))
    status, out, err = run_hierloc(
        "map", "build", "--images", root / "images", "--trajectory", tmp_path / "trajectory.txt", "--trajectory-format", "tum",
        "--image-list", tmp_path / "rgb.txt", "--camera", camera.to_string(), "--no-retrieval", "--out", tmp_path / "map",
    )  # fmt: skip
    assert status == 0, err
    built = Map.load(tmp_path / "map")
    profile = load_profile("default")
    folder, _ = build_map([(n, root / "images" / n, c, T) for n, T, c in frames], profile, retrieval=False, progress=False)
    assert built.keyframe_names == folder.keyframe_names and built.num_points == folder.num_points > 30
    np.testing.assert_allclose(built.keyframe_world_from_camera, folder.keyframe_world_from_camera, atol=1e-6)
    np.testing.assert_allclose(built.points_xyz, folder.points_xyz, atol=1e-4)
    assert built.metadata["keyframe_selection"]["keyframes"] == 4
    assert built.metadata["source"]["trajectory_format"] == "tum"
    status, out, _ = run_hierloc("map", "info", tmp_path / "map")
    info = json.loads(out)
    assert status == 0 and info["keyframe_selection"]["counts"] == {"first": 1, "rotation": 3}  # 25-37 deg apart
    assert "decision" not in info["keyframe_selection"]  # the per-frame lists stay in the manifest
