import json

import numpy as np
import pytest
from helpers import texture, write_manifest, write_png

from hierloc.cli.main import main as hierloc_main
from hierloc.features import SiftExtractor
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
from hierloc.map import MANIFEST, Map, MapError
from hierloc.metrics import build_report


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


# --- cameras: negative focal, aspect mismatch; recall on the full pose -------------------------
def test_negative_or_zero_focal_refused():
    for params in ((-500.0, 500.0, 320.0, 240.0), (500.0, 0.0, 320.0, 240.0)):
        with pytest.raises(ValueError, match="focal length must be > 0"):
            Camera("PINHOLE", 640, 480, params)
    with pytest.raises(ValueError, match="focal length must be > 0"):
        Camera.from_string("SIMPLE_RADIAL 640 480 -500 320 240 0.1")
    with pytest.raises(ValueError, match="camera size"):
        Camera("PINHOLE", 10**9, 480, (500.0, 500.0, 320.0, 240.0))


def test_negative_focal_in_manifest_refused(saved):
    _, path = saved
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["cameras"][0]["params"][0] = -500.0
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"manifest\.json: bad camera.*focal length must be > 0"):
        Map.load(path)


def test_negative_focal_in_query_list_is_a_clear_error(saved, tmp_path, capsys):
    _, path = saved
    (tmp_path / "images").mkdir()
    write_png(tmp_path / "images" / "q.png")
    (tmp_path / "queries.txt").write_text("q.png PINHOLE 64 48 -50 50 32 24\n")
    code = hierloc_main(
        [
            "replay",
            "--map",
            str(path),
            "--images",
            str(tmp_path / "images"),
            "--prior",
            "all",
            "--queries",
            str(tmp_path / "queries.txt"),
            "--out",
            str(tmp_path / "p.jsonl"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "queries.txt:1" in err and "focal length must be > 0" in err


def test_camera_with_another_aspect_refused():
    extractor = SiftExtractor()
    camera = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    with pytest.raises(ValueError, match="frame is 480x480, the intrinsics are for 640x480: the aspect ratios differ"):
        extractor(texture(size=(480, 480)), camera)
    assert extractor(texture(size=(240, 320)), camera).camera.width == 320  # same aspect: scaled


def test_report_recall_on_position_and_rotation():
    records = [
        {"name": "good", "success": True, "position_error_m": 0.004, "rotation_error_deg": 0.3},
        {"name": "flipped", "success": True, "position_error_m": 0.004, "rotation_error_deg": 179.0},
        {"name": "lost", "success": False, "position_error_m": None, "rotation_error_deg": None},
    ]
    report = build_report(records, with_ground_truth=True)
    assert report["recall"]["0.01m"] == pytest.approx(2 / 3)  # the paper's: position only
    assert report["recall_pose"]["0.01m,1.0deg"] == pytest.approx(1 / 3)
    assert report["recall_pose"]["1.0m,10.0deg"] == pytest.approx(1 / 3)
