"""COLMAP/hloc formats: text and binary models, database.db, query lists."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from hierloc.formats.colmap import (
    ColmapError,
    ColmapImage,
    ColmapModel,
    ColmapPoint3D,
    DatabaseImage,
    detect_model_format,
    read_database,
    read_model,
    write_database,
    write_model,
)
from hierloc.formats.queries import load_dataset_queries, load_queries_gt
from hierloc.geometry import Camera, invert_pose, pose_from_qt, rotmat_to_qvec


def synthetic_model(seed: int = 0) -> ColmapModel:
    rng = np.random.default_rng(seed)
    cameras = {
        1: Camera("PINHOLE", 640, 480, (500.25, 501.5, 320.5, 240.125)),
        7: Camera("SIMPLE_RADIAL", 1024, 683, (900.0, 512.0, 341.5, -0.0123)),
    }
    images = {}
    for image_id, camera_id, name in [(1, 1, "a.png"), (2, 7, "sub dir/b c.jpg"), (5, 1, "d.png")]:
        qvec = rotmat_to_qvec(_rotation(rng))
        xys = rng.uniform(0.5, 400.0, (6, 2))
        ids = np.array([-1, 10, 11, -1, 12, 10 if image_id == 5 else -1], dtype=np.int64)
        images[image_id] = ColmapImage(image_id, qvec, rng.standard_normal(3), camera_id, name, xys, ids)
    points = {
        10: ColmapPoint3D(10, rng.standard_normal(3), np.array([1, 2, 3], np.uint8), 0.5, np.array([1, 5]), np.array([1, 5])),
        11: ColmapPoint3D(11, rng.standard_normal(3), np.array([255, 0, 9], np.uint8), 0.25, np.array([1, 2]), np.array([2, 2])),
        12: ColmapPoint3D(12, rng.standard_normal(3), np.array([7, 7, 7], np.uint8), 1.0 / 3.0, np.array([1, 2, 5]), np.array([4, 4, 4])),
    }
    return ColmapModel(cameras, images, points)


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def assert_models_equal(a: ColmapModel, b: ColmapModel) -> None:
    assert a.cameras == b.cameras
    assert sorted(a.images) == sorted(b.images)
    for i in a.images:
        x, y = a.images[i], b.images[i]
        assert (x.id, x.camera_id, x.name) == (y.id, y.camera_id, y.name)
        np.testing.assert_array_equal(x.qvec, y.qvec)
        np.testing.assert_array_equal(x.tvec, y.tvec)
        np.testing.assert_array_equal(x.xys, y.xys)
        np.testing.assert_array_equal(x.point3D_ids, y.point3D_ids)
    assert sorted(a.points3D) == sorted(b.points3D)
    for i in a.points3D:
        x, y = a.points3D[i], b.points3D[i]
        np.testing.assert_array_equal(x.xyz, y.xyz)
        np.testing.assert_array_equal(x.rgb, y.rgb)
        assert x.error == y.error
        np.testing.assert_array_equal(x.image_ids, y.image_ids)
        np.testing.assert_array_equal(x.point2D_idxs, y.point2D_idxs)


def test_text_and_binary_agree(tmp_path):
    model = synthetic_model()
    write_model(model, tmp_path / "txt", ".txt")
    write_model(model, tmp_path / "bin", ".bin")
    assert detect_model_format(tmp_path / "txt") == ".txt"
    assert detect_model_format(tmp_path / "bin") == ".bin"
    from_text = read_model(tmp_path / "txt")
    from_binary = read_model(tmp_path / "bin")
    assert_models_equal(model, from_text)  # text floats are written with repr: exact
    assert_models_equal(from_text, from_binary)
    # text -> binary -> read again
    write_model(from_text, tmp_path / "txt2bin", ".bin")
    assert_models_equal(model, read_model(tmp_path / "txt2bin"))


def test_poses_are_converted_to_world_from_camera():
    image = synthetic_model().images[2]
    camera_from_world = pose_from_qt(image.qvec, image.tvec)
    np.testing.assert_allclose(image.world_from_camera, invert_pose(camera_from_world))
    # the camera centre is -R^T t
    np.testing.assert_allclose(image.world_from_camera[:3, 3], -camera_from_world[:3, :3].T @ image.tvec)


def test_reads_shared_templering_model(dataset):
    model = read_model(dataset("templering") / "map")
    assert model.cameras == {1: Camera("PINHOLE", 640, 480, (1520.4, 1525.9, 302.82, 247.37))}
    assert len(model.images) == 23 and len(model.points3D) == 0
    names = sorted(image.name for image in model.images.values())
    assert names[0] == "templeR0002.png" and names[-1] == "templeR0046.png"
    for image in model.images.values():
        centre = image.world_from_camera[:3, 3]
        axis = image.world_from_camera[:3, 2]
        # cameras on a ring ~0.5-0.6 m around the temple, looking at it
        assert 0.45 < np.linalg.norm(centre) < 0.7
        assert axis @ (-centre / np.linalg.norm(centre)) > 0.98
        assert len(image.xys) == 0


def test_shared_model_round_trips_through_binary(dataset, tmp_path):
    model = read_model(dataset("templering") / "map")
    write_model(model, tmp_path, ".bin")
    assert_models_equal(model, read_model(tmp_path))


def test_malformed_text_line_names_file_and_line(tmp_path):
    write_model(synthetic_model(), tmp_path, ".txt")
    lines = (tmp_path / "images.txt").read_text().splitlines()
    assert lines[5].startswith("2 ")  # 3 comment lines, image 1, its points, image 2
    lines[5] = lines[5].replace(lines[5].split()[3], "0.1x", 1)
    (tmp_path / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ColmapError, match=r"images\.txt:6: not a number"):
        read_model(tmp_path)


def test_malformed_points2d_line(tmp_path):
    write_model(synthetic_model(), tmp_path, ".txt")
    lines = (tmp_path / "images.txt").read_text().splitlines()
    lines[4] += " 12.5"
    (tmp_path / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ColmapError, match=r"images\.txt:5: POINTS2D must be triples"):
        read_model(tmp_path)


def test_unsupported_camera_model_names_the_line(tmp_path):
    write_model(synthetic_model(), tmp_path, ".txt")
    (tmp_path / "cameras.txt").write_text("# c\n1 FULL_OPENCV 10 10 1 1 5 5 0 0 0 0 0 0 0 0\n")
    with pytest.raises(ColmapError, match=r"cameras\.txt:2: camera model FULL_OPENCV is not supported"):
        read_model(tmp_path)


def test_wrong_parameter_count(tmp_path):
    write_model(synthetic_model(), tmp_path, ".txt")
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320\n7 PINHOLE 64 48 1 1 1 1\n")
    with pytest.raises(ColmapError, match=r"cameras\.txt:1: camera model PINHOLE takes 4 parameters, got 3"):
        read_model(tmp_path)


def test_truncated_binary(tmp_path):
    write_model(synthetic_model(), tmp_path, ".bin")
    data = (tmp_path / "points3D.bin").read_bytes()
    (tmp_path / "points3D.bin").write_bytes(data[:-6])
    with pytest.raises(ColmapError, match=r"points3D\.bin: truncated at byte"):
        read_model(tmp_path)
    (tmp_path / "points3D.bin").write_bytes(data + b"\0\0")
    with pytest.raises(ColmapError, match=r"points3D\.bin: 2 unexpected trailing bytes"):
        read_model(tmp_path)


def test_unknown_binary_camera_model(tmp_path):
    write_model(synthetic_model(), tmp_path, ".bin")
    (tmp_path / "cameras.bin").write_bytes(struct.pack("<QiiQQ", 1, 1, 99, 10, 10))
    with pytest.raises(ColmapError, match=r"cameras\.bin: camera 1 \(record 0\) has unknown model id 99"):
        read_model(tmp_path)


def test_dangling_camera_reference(tmp_path):
    model = synthetic_model()
    del model.cameras[7]
    write_model(model, tmp_path, ".txt")
    with pytest.raises(ColmapError, match=r"images\.txt: image 2 \(sub dir/b c\.jpg\) refers to camera 7"):
        read_model(tmp_path)


def test_no_model_in_folder(tmp_path):
    (tmp_path / "cameras.txt").write_text("")
    with pytest.raises(ColmapError, match="no COLMAP model here"):
        read_model(tmp_path)


def test_database_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    cameras = {1: Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))}
    images = [
        DatabaseImage(
            1,
            "a.png",
            1,
            rng.uniform(0, 640, (50, 2)).astype(np.float32).astype(np.float64),
            rng.integers(0, 256, (50, 128), dtype=np.uint8),
            rng.uniform(1, 5, 50).astype(np.float32).astype(np.float64),
        ),
        DatabaseImage(2, "b.png", 1, np.zeros((0, 2)), np.zeros((0, 128), np.uint8)),
    ]
    path = write_database(tmp_path / "database.db", cameras, images)
    read_cameras, read_images = read_database(path)
    assert read_cameras == cameras
    assert sorted(read_images) == ["a.png", "b.png"]
    a = read_images["a.png"]
    np.testing.assert_array_equal(a.keypoints, images[0].keypoints)  # no pixel offset applied
    np.testing.assert_array_equal(a.descriptors, images[0].descriptors)
    np.testing.assert_array_equal(a.sizes, 2 * images[0].scales)
    assert read_images["b.png"].keypoints.shape == (0, 2)


def test_database_bad_blob(tmp_path):
    import sqlite3

    cameras = {1: Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))}
    image = DatabaseImage(1, "a.png", 1, np.ones((4, 2)), np.ones((4, 128), np.uint8))
    path = write_database(tmp_path / "database.db", cameras, [image])
    with sqlite3.connect(path) as connection:
        connection.execute("UPDATE descriptors SET data = ? WHERE image_id = 1", (b"\0" * 100,))
    with pytest.raises(ColmapError, match=r"database\.db: table descriptors: image 1 blob is 100 bytes, expected 512"):
        read_database(path)
    (tmp_path / "junk.db").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ColmapError, match=r"junk\.db: not a COLMAP database"):
        read_database(tmp_path / "junk.db")


def test_dataset_queries_and_ground_truth(dataset):
    root = dataset("templering")
    queries = load_dataset_queries(root)
    assert len(queries) == 24
    assert queries[0] == ("templeR0001.png", Camera("PINHOLE", 640, 480, (1520.4, 1525.9, 302.82, 247.37)))
    truth = load_queries_gt(root / "queries_gt.txt")
    assert sorted(truth) == sorted(name for name, _ in queries)
    # The file holds camera_from_world; the loader returns its inverse.
    first = root.joinpath("queries_gt.txt").read_text().splitlines()[1].split()
    camera_from_world = pose_from_qt([float(v) for v in first[1:5]], [float(v) for v in first[5:8]])
    np.testing.assert_allclose(truth[first[0]], invert_pose(camera_from_world), atol=1e-12)
    assert 0.45 < np.linalg.norm(truth[first[0]][:3, 3]) < 0.7


def test_query_list_errors(tmp_path):
    (tmp_path / "queries_with_intrinsics.txt").write_text("a.png PINHOLE 640 480 500 500 320 240\nb.png PINHOLE 640 x 1 1 1 1\n")
    with pytest.raises(ColmapError, match=r"queries_with_intrinsics\.txt:2:"):
        load_dataset_queries(tmp_path)
    (tmp_path / "queries_gt.txt").write_text("# header\na.png 1 0 0 0 0 0\n")
    with pytest.raises(ColmapError, match=r"queries_gt\.txt:2: expected 'NAME QW QX QY QZ TX TY TZ', got 7 fields"):
        load_queries_gt(tmp_path / "queries_gt.txt")
