"""kapture input: virtual_gallery (a 2-camera rig) and 7-Scenes stairs."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.build.builder import build_map, fundamental_from_poses, match_ratio_mutual, reprojection_errors, sampson_distance
from hierloc.cli.main import main
from hierloc.config import load_profile
from hierloc.features import SiftExtractor
from hierloc.formats.kapture import KaptureError, read_kapture, resolve_kapture_dir
from hierloc.geometry import invert_pose, pose_from_qt
from hierloc.images import read_image
from hierloc.map import Map

# Measured: 2,162 points from the 12 mapping images (default profile); floor with margin.
VIRTUAL_GALLERY_MIN_POINTS = 1500


@pytest.fixture(scope="module")
def gallery(dataset):
    return read_kapture(dataset("virtual_gallery") / "mapping")


def test_reads_virtual_gallery_mapping(gallery):
    assert len(gallery) == 12
    names = [image.name for image in gallery]
    assert sum("/camera_0/" in n for n in names) == 6 and sum("/camera_1/" in n for n in names) == 6
    assert all(image.path.is_file() for image in gallery)
    assert gallery[0].camera.to_string() == "PINHOLE 1920 1080 1371.022 1371.022 959.5 539.5"
    for image in gallery:
        R = image.world_from_camera[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    # camera_1 is the rig's camera_0 turned by 60 degrees about y, 10 cm apart (rigs.txt)
    cam0, cam1 = gallery[0], gallery[1]
    assert cam0.name.endswith("camera_0/rgb_00223.jpg") and cam1.name.endswith("camera_1/rgb_00223.jpg")
    cos = cam0.world_from_camera[:3, 2] @ cam1.world_from_camera[:3, 2]
    assert np.degrees(np.arccos(cos)) == pytest.approx(60.0, abs=1e-6)
    assert np.linalg.norm(cam0.world_from_camera[:3, 3] - cam1.world_from_camera[:3, 3]) == pytest.approx(0.1, abs=1e-6)


def _median_sampson(a, b, features, world_from_camera) -> float:
    fa, fb = features[a], features[b]
    m = match_ratio_mutual(fa.descriptors, fb.descriptors, 0.8)
    F = fundamental_from_poses(invert_pose(world_from_camera[a]), fa.camera.K, invert_pose(world_from_camera[b]), fb.camera.K)
    return float(np.median(sampson_distance(F, fa.keypoints[m[:, 0]], fb.keypoints[m[:, 1]])))


def test_rig_composition_matches_epipolar_geometry(gallery, dataset):
    """Matches between the rig's two cameras at one timestamp follow the epipolar geometry of
    T_cam_world = T_cam_rig * T_rig_world; the inverse rig calibration does not."""
    extractor = SiftExtractor(load_profile("default").features)
    features = {i: extractor(read_image(gallery[i].path), gallery[i].camera) for i in (0, 1)}
    right = {i: gallery[i].world_from_camera for i in (0, 1)}
    assert _median_sampson(0, 1, features, right) < 0.5

    # The same records with rig_from_camera instead of camera_from_rig.
    root = dataset("virtual_gallery") / "mapping" / "sensors"
    rig = {}
    for line in (root / "rigs.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            f = [v.strip() for v in line.split(",")]
            rig[f[1]] = pose_from_qt([float(v) for v in f[2:6]], [float(v) for v in f[6:9]])
    rig_from_world = invert_pose(rig["training_camera_0"]) @ invert_pose(gallery[0].world_from_camera)
    wrong = {i: invert_pose(invert_pose(rig[f"training_camera_{i}"]) @ rig_from_world) for i in (0, 1)}
    assert _median_sampson(0, 1, features, wrong) > 5.0  # measured: 0.08 px right, 32 px wrong


@pytest.fixture(scope="module")
def gallery_map(gallery):
    return build_map(gallery, load_profile("default"), retrieval=False, progress=False)


def test_virtual_gallery_map(gallery_map, tmp_path):
    m, stats = gallery_map
    assert m.num_points >= VIRTUAL_GALLERY_MIN_POINTS
    assert stats["median_reprojection_error_px"] < 1.0
    errors = reprojection_errors(m)
    assert np.median(errors) < 1.0 and errors.max() <= 2.0 + 1e-3
    # points from both rig cameras: the composition is right for camera_1 too
    per_keyframe = np.diff(m.keyframe_obs_indptr)
    camera_1 = np.array(["/camera_1/" in name for name in m.keyframe_names])
    assert per_keyframe[camera_1].min() > 50 and per_keyframe[~camera_1].min() > 50
    assert m.cameras[0].to_string().startswith("PINHOLE 640 360 ")
    m.save(tmp_path / "gallery")
    assert Map.load(tmp_path / "gallery", verify=True).num_points == m.num_points


def test_reads_virtual_gallery_query(dataset):
    queries = read_kapture(resolve_kapture_dir(dataset("virtual_gallery"), "query"))
    assert len(queries) == 4
    # each query is its own sensor with its own focal length, posed directly (no rig)
    focals = sorted(q.camera.params[0] for q in queries)
    assert focals == [879.8295, 1259.807, 1348.513, 1760.185]
    assert all(q.path.is_file() for q in queries)


def test_reads_stairs(dataset):
    root = dataset("stairs")
    mapping = read_kapture(resolve_kapture_dir(root, "mapping"))
    query = read_kapture(root / "query")
    assert [m.name for m in mapping][:2] == ["seq-02/frame-000000.color.jpg", "seq-02/frame-000001.color.jpg"]
    assert len(mapping) == 6 and len(query) == 6
    assert mapping[0].camera.to_string() == "SIMPLE_PINHOLE 640 480 525.0 320.0 240.0"
    centres = np.array([m.world_from_camera[:3, 3] for m in mapping])
    # consecutive frames of one sequence are millimetres apart, the two sequences over a metre
    assert np.linalg.norm(centres[1] - centres[0]) < 0.02
    assert np.linalg.norm(centres[3] - centres[0]) > 1.0


def test_import_kapture_cli(dataset, tmp_path, capsys):
    status = main(["map", "import-kapture", str(dataset("virtual_gallery")), "--out", str(tmp_path / "m"), "--no-retrieval"])
    assert status == 0
    assert "points:" in capsys.readouterr().out
    assert Map.load(tmp_path / "m").num_keyframes == 12


def test_import_kapture_stairs_names_missing_images(dataset, tmp_path, capsys):
    root = dataset("stairs")
    if all(image.path.is_file() for image in read_kapture(root / "mapping")):
        pytest.skip("the stairs colour images are present here")
    # The shared copy of stairs carries poses and depth records but no colour images.
    status = main(["map", "import-kapture", str(root), "--out", str(tmp_path / "m"), "--no-retrieval"])
    assert status == 2
    assert "frame-000000.color.jpg: cannot read image" in capsys.readouterr().err


def test_malformed_kapture(tmp_path):
    sensors = tmp_path / "k" / "sensors"
    sensors.mkdir(parents=True)
    (sensors / "sensors.txt").write_text("# kapture format: 1.1\ncam, , camera, PINHOLE, 64, 48, 50, 50, 32, 24\n")
    (sensors / "records_camera.txt").write_text("0, cam, a.jpg\n1, cam, b.jpg\n")
    (sensors / "trajectories.txt").write_text("0, cam, 1, 0, 0, 0, 0, 0, 0\n1, cam, 1, 0, 0\n")
    with pytest.raises(KaptureError, match=r"trajectories\.txt:2: expected at least 9 comma-separated fields, got 5"):
        read_kapture(tmp_path / "k")
    (sensors / "trajectories.txt").write_text("0, cam, 1, 0, 0, 0, 0, 0, 0\n")
    with pytest.raises(KaptureError, match=r"records_camera\.txt:2: no pose for camera 'cam' at timestamp 1"):
        read_kapture(tmp_path / "k")
    assert [i.name for i in read_kapture(tmp_path / "k", require_poses=False)] == ["a.jpg"]
    (sensors / "sensors.txt").write_text("cam, , camera, FISHEYE_X, 64, 48, 1\n")
    with pytest.raises(KaptureError, match=r"sensors\.txt:1: camera model FISHEYE_X is not supported"):
        read_kapture(tmp_path / "k")
    with pytest.raises(KaptureError, match=r"mapping is a kapture folder \(no sensors/ directory\)"):
        resolve_kapture_dir(tmp_path)
