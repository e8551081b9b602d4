"""Map building from known poses (templering, herzjesu), its stages, and import-colmap."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hierloc.build.builder import build_map, build_map_from_colmap, reprojection_errors
from hierloc.cli.main import main
from hierloc.config import BuildConfig, load_profile
from hierloc.formats.colmap import ColmapImage, ColmapModel, ColmapPoint3D, DatabaseImage, write_database, write_model
from hierloc.geometry import Camera, invert_pose, pose_matrix, pose_to_qt, project
from hierloc.map import Map
from hierloc.build.pairs import (
    fundamental_from_poses,
    keyframe_depths,
    match_ratio_mutual,
    sampson_distance,
    select_pairs,
    select_wide_pairs,
    undistort_keypoints,
    view_overlap,
)
from hierloc.build.triangulation import build_tracks, filter_and_triangulate, medoid_ranks, triangulate_tracks

# Floors measured on this machine (default profile and BuildConfig, 640 px features), with
# ~30 % margin: templering 4,342 points, herzjesu 7,104 points.
TEMPLERING_MIN_POINTS = 3000
HERZJESU_MIN_POINTS = 5000


# --- stages on exact synthetic data --------------------------------------------------------------
def look_at(centre, target) -> np.ndarray:
    """world_from_camera of a camera at ``centre`` looking at ``target`` (y roughly down)."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pose_matrix(np.stack([x, y, z], axis=1), centre)


K = np.array([[500.0, 0.0, 320.5], [0.0, 500.0, 240.5], [0.0, 0.0, 1.0]])


def test_triangulation_exact_on_noise_free_tracks():
    rng = np.random.default_rng(0)
    poses = np.stack([look_at(np.array([x, 0.0, -4.0]), [0, 0, 0]) for x in (-1.0, 0.0, 0.7, 1.5)])
    camera_from_world = np.stack([invert_pose(T) for T in poses])
    points = rng.uniform(-1, 1, (50, 3))
    obs_track, obs_image, obs_xy = [], [], []
    for p in range(50):
        seen = rng.choice(4, size=int(rng.integers(2, 5)), replace=False)
        for k in seen:
            xy, depth = project(camera_from_world[k], K, points[p : p + 1])
            assert depth[0] > 0
            obs_track.append(p), obs_image.append(k), obs_xy.append(xy[0])
    Ks = np.stack([K] * 4)
    result = triangulate_tracks(np.array(obs_track), np.array(obs_image), np.array(obs_xy), camera_from_world, Ks, 50)
    np.testing.assert_allclose(result, points, atol=1e-9)
    # a track with a single observation cannot be triangulated
    single = triangulate_tracks(np.array([0]), np.array([0]), np.array([obs_xy[0]]), camera_from_world, Ks, 1)
    assert np.isnan(single).all()


def test_undistort_keypoints_inverts_opencv_distortion():
    import cv2

    camera = Camera("OPENCV", 640, 480, (500.0, 498.0, 320.5, 240.5, -0.25, 0.08, 0.001, -0.0005))
    points = np.random.default_rng(4).uniform([-0.5, -0.4, 1.0], [0.5, 0.4, 2.0], (40, 3))
    distorted, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.K, camera.distortion)
    pinhole, _ = project(np.eye(4), camera.K, points)
    np.testing.assert_allclose(undistort_keypoints(distorted[:, 0], camera), pinhole, atol=1e-6)
    assert np.abs(distorted[:, 0] - pinhole).max() > 5  # the distortion is not negligible
    plain = Camera("PINHOLE", 640, 480, (500.0, 498.0, 320.5, 240.5))
    np.testing.assert_array_equal(undistort_keypoints(pinhole, plain), pinhole)


def test_one_undistortion_rule_for_build_and_covariance():
    """build.undistort_keypoints is geometry.undistort_points (the one rule, which the pose
    covariance uses too): converged in the corners."""
    import cv2

    from hierloc.geometry import undistort_points

    camera = Camera("OPENCV", 640, 480, (500.0, 498.0, 320.5, 240.5, -0.3, 0.1, 0.001, -0.0005))
    corners = np.array([[-0.62, -0.46, 1.0], [0.62, 0.46, 1.0], [0.6, -0.45, 1.0]])  # the image's corners
    distorted, _ = cv2.projectPoints(corners, np.zeros(3), np.zeros(3), camera.K, camera.distortion)
    pinhole, _ = project(np.eye(4), camera.K, corners)
    result = undistort_keypoints(distorted[:, 0], camera)
    np.testing.assert_allclose(result, undistort_points(distorted[:, 0], camera.K, camera.distortion))
    np.testing.assert_allclose(result, pinhole, atol=1e-6)


def test_epipolar_distance_of_known_pose():
    a = look_at(np.array([0.0, 0.0, -4.0]), [0, 0, 0])
    b = look_at(np.array([1.0, 0.2, -3.5]), [0, 0, 0])
    F = fundamental_from_poses(invert_pose(a), K, invert_pose(b), K)
    points = np.random.default_rng(1).uniform(-1, 1, (20, 3))
    xa, _ = project(invert_pose(a), K, points)
    xb, _ = project(invert_pose(b), K, points)
    np.testing.assert_allclose(sampson_distance(F, xa, xb), 0.0, atol=1e-9)
    # a 3 px shift perpendicular to the epipolar line is ~3 px away (Sampson ~ geometric)
    line = F @ np.append(xa[0], 1.0)
    normal = line[:2] / np.linalg.norm(line[:2])
    shifted = sampson_distance(F, xa[:1], xb[:1] + 3.0 * normal)
    assert 1.4 < shifted[0] < 3.1


def test_ratio_mutual_matching():
    rng = np.random.default_rng(2)
    a = rng.integers(0, 256, (200, 128), dtype=np.uint8)
    noise = rng.integers(0, 3, (150, 128)).astype(np.uint8)
    b = np.concatenate([rng.integers(0, 256, (60, 128), dtype=np.uint8), a[:150] + noise])
    m = match_ratio_mutual(a, b, 0.8)
    np.testing.assert_array_equal(m[:, 1], m[:, 0] + 60)
    assert len(m) == 150
    assert match_ratio_mutual(a[:0], b, 0.8).shape == (0, 2)
    # a duplicated descriptor makes the ratio 1: ambiguous, refused
    assert len(match_ratio_mutual(a[:1], np.concatenate([a[:1], a[:1]]), 0.8)) == 0


def test_tracks_refuse_conflicting_matches():
    offsets = np.array([0, 3, 6, 9])  # three images of three keypoints
    matches = [
        (0, 1, np.array([[0, 0], [1, 1]])),
        (1, 2, np.array([[0, 2], [1, 1]])),
        (0, 2, np.array([[1, 0]])),  # would join keypoints 0 and 1 of image 2: refused
    ]
    track, image, keypoint, refused = build_tracks(offsets, matches)
    assert refused == 1
    tracks = {}
    for t, i, k in zip(track, image, keypoint):
        tracks.setdefault(int(t), set()).add((int(i), int(k)))
    assert sorted(map(sorted, tracks.values())) == [[(0, 0), (1, 0), (2, 2)], [(0, 1), (1, 1), (2, 1)]]
    # best first: when the conflicting match is the best one, it wins and the worse one is refused
    with_distances = [(i, j, m, np.full(len(m), 100.0)) for i, j, m in matches[:2]] + [(0, 2, matches[2][2], np.array([1.0]))]
    track, image, keypoint, refused = build_tracks(offsets, with_distances)
    assert refused == 1
    pairs = {(int(i), int(k)) for i, k in zip(image, keypoint)}
    assert pairs == {(0, 0), (1, 0), (2, 2), (0, 1), (1, 1), (2, 0)}
    empty = build_tracks(offsets, [])
    assert all(len(x) == 0 for x in empty[:3]) and empty[3] == 0


def test_pair_selection_uses_centres_and_directions():
    ring = [look_at(np.array([4 * np.cos(t), 0.0, 4 * np.sin(t)]), [0, 0, 0]) for t in np.radians(np.arange(0, 360, 20))]
    pairs = select_pairs(np.stack(ring), num_pairs=2, max_view_angle_deg=60)
    assert {(0, 1), (0, 17)} <= {tuple(p) for p in pairs} and (0, 2) not in {tuple(p) for p in pairs}
    assert all(min(abs(i - j), 18 - abs(i - j)) == 1 for i, j in pairs)
    # cameras whose optical axes are more than 50 degrees apart never pair, whatever k
    far = select_pairs(np.stack(ring), num_pairs=17, max_view_angle_deg=50)
    assert {min(abs(i - j), 18 - abs(i - j)) for i, j in far} == {1, 2}
    assert len(far) == 36
    # two cameras at the same centre (a rotating rig) cannot triangulate
    assert len(select_pairs(np.stack([np.eye(4), np.eye(4)]), 5, 60)) == 0


def test_split_tracks_makes_one_point_per_consistent_subset():
    """A track that chained two different points (and one stray keypoint) becomes two points;
    the old rule (one DLT over the whole track) fitted neither and kept nothing."""
    poses = np.stack([look_at(np.array([x, 0.0, -4.0]), [0, 0, 0]) for x in np.linspace(-1.5, 1.5, 7)])
    camera_from_world = np.stack([invert_pose(T) for T in poses])
    Ks = np.stack([K] * 7)
    first, second = np.array([[0.3, -0.2, 0.1]]), np.array([[-0.5, 0.4, 0.6]])
    obs_xy = [project(camera_from_world[k], K, first)[0][0] for k in range(3)]
    obs_xy += [project(camera_from_world[k], K, second)[0][0] for k in range(3, 6)]
    obs_xy.append(project(camera_from_world[6], K, first)[0][0] + [40.0, -25.0])  # a stray keypoint
    obs_track, obs_image, obs_xy = np.zeros(7, dtype=np.int64), np.arange(7), np.array(obs_xy)
    config = BuildConfig()
    centres = poses[:, :3, 3]
    track, points, keep, valid, counts = filter_and_triangulate(obs_track, obs_image, obs_xy, camera_from_world, Ks, centres, config)
    assert valid.sum() == 2 and counts["points_from_splits"] == 1 and counts["observations_without_point"] == 1
    assert not keep[6] and len(set(track[:3])) == 1 and len(set(track[3:6])) == 1 and track[0] != track[3]
    np.testing.assert_allclose(points[track[0]], first[0], atol=1e-6)
    np.testing.assert_allclose(points[track[3]], second[0], atol=1e-6)
    legacy = replace(config, max_points_per_track=0)
    _, _, _, legacy_valid, _ = filter_and_triangulate(obs_track, obs_image, obs_xy, camera_from_world, Ks, centres, legacy)
    assert legacy_valid.sum() == 0
    # rays all closer than the angle threshold: counted as too narrow, no point
    close = np.stack([look_at(np.array([x, 0.0, -4.0]), [0, 0, 0]) for x in (0.0, 0.01, 0.02)])
    close_cfw = np.stack([invert_pose(T) for T in close])
    xy = np.array([project(close_cfw[k], K, first)[0][0] for k in range(3)])
    track_of = np.zeros(3, np.int64)
    _, _, _, narrow_valid, narrow = filter_and_triangulate(track_of, np.arange(3), xy, close_cfw, Ks[:3], close[:, :3, 3], config)
    assert narrow_valid.sum() == 0 and narrow["tracks_too_narrow"] == 1


def turning_in_place(num: int = 36) -> np.ndarray:
    """A camera turning a full circle about the vertical while drifting ~2 cm: the world_from_camera of each frame."""
    poses = []
    for k, angle in enumerate(np.radians(np.arange(num) * 360.0 / num)):
        centre = np.array([0.02 * np.cos(2 * angle), 0.0, 0.02 * np.sin(3 * angle)]) + [0.0005 * k, 0.0, 0.0]
        poses.append(look_at(centre, centre + [np.sin(angle), 0.0, np.cos(angle)]))
    return np.stack(poses)


def test_wide_pairs_give_a_camera_turning_in_place_an_angle():
    poses = turning_in_place()
    camera = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    cameras = [camera] * len(poses)
    assert view_overlap(poses, cameras, 0)[0] == 1.0
    overlap = view_overlap(poses, cameras, 0)
    assert overlap[9] == 0.0 and 0.5 < overlap[1] < 1.0  # 90 degrees apart: nothing in common; 10 degrees: most
    nearest = select_pairs(poses, 3, 60.0)
    depths = np.full(len(poses), 0.5)  # a room half a metre away
    pairs = select_wide_pairs(poses, cameras, depths, nearest, 3, 4.0, 0.5)
    added = sorted({tuple(p) for p in pairs.tolist()} - {tuple(p) for p in nearest.tolist()})
    assert len(added) > 0 and {tuple(p) for p in nearest.tolist()} <= {tuple(p) for p in pairs.tolist()}
    centres = poses[:, :3, 3]
    for i, j in added:
        assert view_overlap(poses, cameras, i)[j] >= 0.5
    widest = lambda ps: max(np.linalg.norm(centres[i] - centres[j]) for i, j in ps)  # noqa: E731
    assert widest(pairs) > widest(nearest)
    # no depth known (no matches): nothing added
    assert len(select_wide_pairs(poses, cameras, np.full(len(poses), np.nan), nearest, 3, 4.0, 0.5)) == len(nearest)


def test_keyframe_depths_from_matches():
    from hierloc.build.builder import _KeyframeFeatures

    poses = np.stack([look_at(np.array([x, 0.0, -4.0]), [0, 0, -1.0]) for x in (0.0, 0.05)])
    camera_from_world = np.stack([invert_pose(T) for T in poses])
    camera = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.5, 240.5))
    points = np.random.default_rng(5).uniform([-0.4, -0.3, -1.2], [0.4, 0.3, -0.8], (60, 3))  # 2.8-3.2 m in front
    keyframes = [_KeyframeFeatures(project(c, K, points)[0], np.zeros((60, 128), np.uint8), camera, None, None) for c in camera_from_world]
    matches = [(0, 1, np.stack([np.arange(60), np.arange(60)], axis=1), np.zeros(60))]
    depths = keyframe_depths(matches, keyframes, camera_from_world, poses[:, :3, 3])
    expected = [1.0 / np.median(1.0 / project(c, K, points)[1]) for c in camera_from_world]
    np.testing.assert_allclose(depths, expected, rtol=1e-6)


def test_medoid_is_the_most_central_descriptor():
    d = np.zeros((4, 128), dtype=np.uint8)
    d[1, 0] = 10
    d[2, 0] = 12  # obs 1 and 2 are close; 0 is between the others and 3 is far
    d[0, 0] = 11
    d[3, 0] = 200
    ranks = medoid_ranks(np.array([0, 0, 0, 0]), d, 1)
    assert ranks[0] == 0 and ranks[3] == 3


def test_single_keyframe_gives_an_empty_map(tmp_path):
    import cv2

    image = (np.random.default_rng(3).uniform(0, 255, (120, 160))).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), image)
    camera = Camera("PINHOLE", 160, 120, (100.0, 100.0, 80.0, 60.0))
    m, stats = build_map([("a.png", tmp_path / "a.png", camera, np.eye(4))], retrieval=False, progress=False)
    assert (m.num_keyframes, m.num_points, stats["pairs"]) == (1, 0, 0)
    m.save(tmp_path / "map")
    loaded = Map.load(tmp_path / "map", verify=True)
    assert loaded.num_points == 0 and not loaded.has("points_freak")  # production maps carry no FREAK (build.freak)
    assert loaded.metadata["build"]["stats"]["median_reprojection_error_px"] is None


def test_build_refuses_image_of_wrong_size(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((100, 100), np.uint8))
    camera = Camera("PINHOLE", 160, 120, (100.0, 100.0, 80.0, 60.0))
    with pytest.raises(ValueError, match=r"a\.png: image is 100x100 but its camera says 160x120"):
        build_map([("a.png", tmp_path / "a.png", camera, np.eye(4))], retrieval=False, progress=False)


@pytest.mark.slow
def test_synthetic_room_points_lie_on_its_planes(tmp_path):
    """Data-free end to end: the generated room has exact poses and geometry, so every
    triangulated point must lie on one of its textured planes."""
    from hierloc.tools.synthetic import build_scene, generate_scene

    root = generate_scene(tmp_path / "room", num_map_frames=10, num_query_frames=1)
    m, stats = build_map_from_colmap(root / "map", root / "images", retrieval=False, progress=False)
    assert m.num_points > 1000 and stats["median_reprojection_error_px"] < 0.5
    points = np.asarray(m.points_xyz)
    distance = np.full(len(points), np.inf)
    for plane in build_scene(10, 1).planes:
        normal = np.cross(plane.u_axis, plane.v_axis)
        relative = points - plane.origin
        s, t = relative @ plane.u_axis, relative @ plane.v_axis
        inside = (s > -0.05) & (s < plane.u_length + 0.05) & (t > -0.05) & (t < plane.v_length + 0.05)
        distance = np.minimum(distance, np.where(inside, np.abs(relative @ normal) / np.linalg.norm(normal), np.inf))
    # measured: median 4 mm, 90 % within 1.7 cm (walls 3-5 m away, 0.7 m baselines)
    assert np.median(distance) < 0.01
    assert np.mean(distance < 0.03) > 0.9


# --- real data -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def herzjesu_build(dataset):
    root = dataset("herzjesu")
    # an evaluation map (FREAK per point, build.freak): the production default has none
    return build_map_from_colmap(
        root / "map", root / "images", load_profile("default").replace(build={"freak": True}), retrieval=False, progress=False
    )


def check_built_map(m: Map, min_points: int) -> None:
    assert m.num_points >= min_points
    errors = reprojection_errors(m)  # independent of the builder: cv2.projectPoints
    assert np.median(errors) < 1.0
    assert errors.max() <= BuildConfig().max_reprojection_px + 1e-3
    assert m.track_lengths().min() >= 2
    assert not m.has("points_freak") or m.points_freak.shape == (m.num_points, 64)
    # every observation in front of its keyframe
    for k in range(m.num_keyframes):
        points = np.asarray(m.points_xyz)[m.keyframe_points(k)]
        _, depth = project(invert_pose(m.keyframe_world_from_camera[k]), m.keyframe_camera_model(k).K, points)
        assert (depth > 0).all()


def test_templering_build(templering_map, capsys):
    m = Map.load(templering_map)
    check_built_map(m, TEMPLERING_MIN_POINTS)
    # a production map: no FREAK, so no point was dropped for the Direct+FREAK baseline (issue 17)
    assert not m.has("points_freak") and m.metadata["build"]["stats"]["points_without_freak"] == 0
    assert m.cameras[0].width == 640  # 640x480 images need no resize
    stats = m.metadata["build"]["stats"]
    assert stats["points"] == m.num_points
    assert stats["median_reprojection_error_px"] < 1.0
    assert main(["map", "verify", str(templering_map)]) == 0
    assert f"OK (23 keyframes, {m.num_points} points" in capsys.readouterr().out


def test_herzjesu_build(herzjesu_build, tmp_path):
    m, stats = herzjesu_build
    check_built_map(m, HERZJESU_MIN_POINTS)
    assert m.points_freak.shape == (m.num_points, 64)  # the evaluation map: FREAK for every point kept
    assert stats["median_reprojection_error_px"] < 1.0
    assert stats["mean_track_length"] > 2.5
    # 1024x683 images, features at the query size: the stored camera is the 640-wide one
    assert (m.cameras[0].width, m.cameras[0].height) == (640, 427)
    assert m.cameras[0].K[0, 0] == pytest.approx(919.826667 * 640 / 1024)
    m.save(tmp_path / "herzjesu")
    assert main(["map", "verify", str(tmp_path / "herzjesu")]) == 0


def test_build_refuses_missing_image(dataset, tmp_path, capsys):
    root = dataset("templering")
    (tmp_path / "images").mkdir()
    status = main(
        [
            "map",
            "build",
            "--colmap",
            str(root / "map"),
            "--images",
            str(tmp_path / "images"),
            "--out",
            str(tmp_path / "out"),
            "--no-retrieval",
        ]
    )
    assert status == 2
    assert "templeR0002.png: cannot read image" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def map_to_colmap(m: Map, folder, images_dir_scale: float = 1.0):
    """A COLMAP model + database.db holding a hierloc map (each observation gets its point's
    descriptor), to exercise import-colmap."""
    cameras = {c + 1: camera for c, camera in enumerate(m.cameras)}
    images, points, rows = {}, {}, []
    tracks = {p: ([], []) for p in range(m.num_points)}
    for k, name in enumerate(m.keyframe_names):
        start, end = m.keyframe_obs_indptr[k : k + 2]
        point_ids = np.asarray(m.keyframe_obs_point[start:end], dtype=np.int64)
        xys = np.asarray(m.keyframe_obs_xy[start:end], dtype=np.float64)
        qvec, tvec = pose_to_qt(invert_pose(m.keyframe_world_from_camera[k]))
        images[k + 1] = ColmapImage(k + 1, qvec, tvec, int(m.keyframe_camera[k]) + 1, name, xys, point_ids + 1)
        for index, p in enumerate(point_ids):
            tracks[int(p)][0].append(k + 1)
            tracks[int(p)][1].append(index)
        rows.append(
            DatabaseImage(
                k + 1, name, int(m.keyframe_camera[k]) + 1, xys, np.asarray(m.points_descriptor)[point_ids], np.full(len(xys), 2.0)
            )
        )
    for p, (image_ids, indices) in tracks.items():
        points[p + 1] = ColmapPoint3D(
            p + 1, np.asarray(m.points_xyz[p]), np.zeros(3, np.uint8), 0.5, np.array(image_ids), np.array(indices)
        )
    write_model(ColmapModel(cameras, images, points), folder / "sparse", ".bin")
    write_database(folder / "database.db", cameras, rows)
    return folder / "sparse", folder / "database.db"


@pytest.fixture
def colmap_copy(templering_map, tmp_path):
    """(the templering map, its COLMAP sparse folder, its database.db), written by map_to_colmap."""
    original = Map.load(templering_map)
    return (original, *map_to_colmap(original, tmp_path))


def import_colmap_args(sparse, database, images, out):
    return ("map", "import-colmap", sparse, "--database", database, "--images", images, "--out", out, "--no-retrieval")


def test_import_colmap_round_trip(dataset, colmap_copy, tmp_path, run_hierloc):
    original, sparse, database = colmap_copy
    out = tmp_path / "imported"
    status, stdout, _ = run_hierloc(
        *import_colmap_args(sparse, database, dataset("templering") / "images", out),
        "--units",
        "metres",
        # the database holds the map's own descriptors (RootSIFT with the default profile)
        "--database-descriptors",
        original.local_descriptor_kind,
    )
    assert status == 0
    assert "median_reprojection_error_px" in stdout
    imported = Map.load(out, verify=True)
    assert imported.local_descriptor_kind == original.local_descriptor_kind
    assert imported.keyframe_obs_descriptor.shape == (imported.num_observations, 128)
    assert imported.keyframe_names == original.keyframe_names
    np.testing.assert_allclose(imported.keyframe_world_from_camera, original.keyframe_world_from_camera, atol=1e-12)
    # FREAK may drop a few border points; every kept point must be an original one, unchanged
    assert imported.num_points >= 0.95 * original.num_points

    # SIFT puts several orientations at one location, so xyz alone is not unique: key on both.
    def keys(m):
        return [tuple(x) + (d.tobytes(),) for x, d in zip(np.asarray(m.points_xyz), np.asarray(m.points_descriptor))]

    lookup = {key: p for p, key in enumerate(keys(original))}
    assert len(lookup) == original.num_points
    source = np.array([lookup[key] for key in keys(imported)])
    np.testing.assert_array_equal(imported.track_lengths(), original.track_lengths()[source])
    for p in range(0, imported.num_points, 97):
        np.testing.assert_array_equal(np.sort(imported.point_keyframes(p)), np.sort(original.point_keyframes(source[p])))
    assert not imported.has("points_freak")  # --freak not given: a production map
    errors = reprojection_errors(imported)
    assert np.median(errors) < 1.0


def test_import_colmap_refuses_unknown_image(colmap_copy, tmp_path, run_hierloc):
    original, sparse, database = colmap_copy
    write_database(database, {c + 1: cam for c, cam in enumerate(original.cameras)}, [])
    status, _, err = run_hierloc(*import_colmap_args(sparse, database, tmp_path, tmp_path / "out"))
    assert status == 2
    assert "is not in the database" in err


def test_import_colmap_refuses_a_database_from_another_model(colmap_copy, tmp_path, run_hierloc):
    _, sparse, database = colmap_copy
    from hierloc.formats.colmap import read_database

    cameras, rows = read_database(database)
    rows["templeR0004.png"].keypoints[:] += 1.0  # not the keypoints the model's POINTS2D index
    write_database(database, cameras, list(rows.values()))
    status, _, err = run_hierloc(*import_colmap_args(sparse, database, tmp_path, tmp_path / "out"))
    assert status == 2
    assert "the keypoints of templeR0004.png differ from the POINTS2D" in err


@pytest.mark.slow
def test_density_fix_on_real_data(dataset):
    """Issue 18: on 60 frames of tum_rpy (a hand-held camera turning in place) the robust
    per-track initialisation and the wide pairs keep far more points than the old rules (nearest
    centres, one DLT per track, per-observation drops) at no worse a reprojection error.
    Measured here: 649 -> 3,668 points, mean error 0.914 -> 0.883 px."""
    from hierloc.build.builder import Geometry, extract_keyframes, pairs_and_matches, tracks_and_points
    from hierloc.features import make_extractor
    from hierloc.formats.colmap import read_model
    from hierloc.build.triangulation import reproject

    root = dataset("tum_rpy")
    model = read_model(root / "map")
    first = [im for _, im in sorted(model.images.items())][:60]
    images = [(im.name, root / "images" / im.name, model.cameras[im.camera_id], im.world_from_camera) for im in first]
    profile = load_profile("default")
    keyframes = extract_keyframes(images, make_extractor(profile.features, profile.retrieval), False, False)
    geometry = Geometry.of(np.stack([T for *_, T in images]), keyframes)
    pinhole = np.concatenate([undistort_keypoints(kf.keypoints, kf.camera) for kf in keyframes])
    result = {}
    for name, config in (("old", replace(profile.build, num_wide_pairs=0, max_points_per_track=0)), ("new", profile.build)):
        stats = {}
        observations = tracks_and_points(keyframes, geometry, pairs_and_matches(keyframes, geometry, config, False, stats), config, stats)
        errors, depth = reproject(
            observations.points,
            observations.obs_track,
            observations.obs_image,
            pinhole[observations.obs_global],
            geometry.camera_from_world,
            geometry.K,
        )
        assert (depth > 0).all() and errors.max() <= config.max_reprojection_px
        # every track is accounted for: points = tracks - without a point + splits - each filter
        dropped = stats.get("tracks_without_point", 0) + stats["points_dropped_reprojection"] + stats["points_dropped_angle"]
        assert len(observations.points) == stats["tracks"] - dropped + stats.get("points_from_splits", 0)
        result[name] = (len(observations.points), errors.mean(), stats)
    (old_points, old_error, old_stats), (new_points, new_error, new_stats) = result["old"], result["new"]
    assert new_points >= 3 * old_points
    assert new_error <= old_error
    assert new_stats["pairs_wide"] > 0 and new_stats["pairs_nearest"] == old_stats["pairs_nearest"]


def test_fast_pair_selection_equals_the_plain_rules():
    """select_pairs (blocked, partition) and wide_partners (overlap a batch at a time) against the
    plain rules they replace (every candidate sorted stably), on random and gridded poses (ties)."""
    import cv2

    from hierloc.build.pairs import view_overlap_arrays, wide_partners

    def plain_pairs(T, k, angle):
        centres, directions = T[:, :3, 3], T[:, :3, 2]
        extent = max(float(np.linalg.norm(centres.max(0) - centres.min(0))), 1e-12)
        pairs = set()
        for i in range(len(T)):
            distance = np.linalg.norm(centres - centres[i], axis=1)
            allowed = (directions @ directions[i] >= np.cos(np.radians(angle))) & (distance > 1e-9 * extent)
            allowed[i] = False
            c = np.flatnonzero(allowed)
            pairs.update((min(i, int(j)), max(i, int(j))) for j in c[np.argsort(distance[c], kind="stable")[: min(k, len(T) - 1)]])
        return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)

    def plain_wide(T, K, size, depths, i, k, angle, overlap):
        baseline = np.linalg.norm(T[:, :3, 3] - T[i, :3, 3], axis=1)
        rays_angle = 2.0 * np.arctan2(0.5 * baseline, 0.5 * (depths + depths[i]))
        allowed = (view_overlap_arrays(T, K, size, i) >= overlap) & (baseline > 0)
        allowed[i] = False
        c = np.flatnonzero(allowed)
        return c[np.argsort(np.abs(rays_angle[c] - np.radians(angle)), kind="stable")[:k]]

    rng = np.random.default_rng(3)
    for trial in range(8):
        n = int(rng.integers(2, 150))
        T = np.tile(np.eye(4), (n, 1, 1))
        for j in range(n):
            T[j, :3, :3] = cv2.Rodrigues(rng.normal(scale=0.4, size=3))[0]
        T[:, :3, 3] = rng.integers(0, 4, (n, 3)) if trial % 2 else rng.normal(size=(n, 3))
        for k, angle in ((5, 60.0), (1, 30.0), (20, 180.0)):
            np.testing.assert_array_equal(select_pairs(T, k, angle, block=16), plain_pairs(T, k, angle))
        K = np.tile(np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]), (n, 1, 1))
        size = np.tile([320.0, 240.0], (n, 1))
        depths = rng.uniform(1, 5, n)
        for i in range(0, n, max(1, n // 6)):
            for k, angle, overlap in ((5, 4.0, 0.5), (30, 10.0, 0.0)):
                expected = plain_wide(T, K, size, depths, i, k, angle, overlap)
                np.testing.assert_array_equal(wide_partners(T, K, size, depths, i, k, angle, overlap, batch=8), expected)
