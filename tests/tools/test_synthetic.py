"""The synthetic scene generator (layout, exact ground truth, renderer geometry) and synthetic maps."""

from __future__ import annotations

import types

import cv2
import numpy as np
import pytest

from hierloc.formats.colmap import read_model
from hierloc.formats.queries import load_dataset_queries, load_queries_gt
from hierloc.geometry import Camera, invert_pose, project
from hierloc.map import Map, verify_map
from hierloc.tools import synthetic
from hierloc.tools.synthetic import Plane, build_scene, generate_scene, look_pose, render_view, synthetic_map

# Small scenes keep the file fast; the renderer does not depend on the image size.
SMALL = dict(num_map_frames=6, num_query_frames=3, width=320, height=240, seed=3)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic") / "scene"
    return generate_scene(out, **SMALL)


@pytest.fixture(scope="module")
def scene():
    return build_scene(**SMALL)


def _bilinear(image: np.ndarray, xy_index: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float image at OpenCV index coordinates (one row per point)."""
    map_x = xy_index[:, 0].astype(np.float32).reshape(-1, 1)
    map_y = xy_index[:, 1].astype(np.float32).reshape(-1, 1)
    return cv2.remap(image.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)[:, 0]


# --- layout -------------------------------------------------------------------------------------
def test_layout_files_and_counts(small_scene):
    for relative in (
        "map/cameras.txt",
        "map/images.txt",
        "map/points3D.txt",
        "queries_with_intrinsics.txt",
        "queries_gt.txt",
        "README.md",
        "scene.json",
    ):
        assert (small_scene / relative).is_file(), relative
    images = sorted(p.name for p in (small_scene / "images").iterdir())
    assert images == [f"map_{k:04d}.png" for k in range(6)] + [f"query_{j:04d}.png" for j in range(3)]
    for name in images:
        image = cv2.imread(str(small_scene / "images" / name), cv2.IMREAD_UNCHANGED)
        assert image.shape == (240, 320, 3) and image.dtype == np.uint8
        assert image.std() > 20  # textured, not blank
    # The query trajectory is lit differently: dimmer and warmer (less blue than red).
    map_image = cv2.imread(str(small_scene / "images" / "map_0000.png")).reshape(-1, 3).mean(axis=0)
    query_image = cv2.imread(str(small_scene / "images" / "query_0000.png")).reshape(-1, 3).mean(axis=0)
    assert query_image.mean() < 0.85 * map_image.mean()
    assert query_image[0] / query_image[2] < map_image[0] / map_image[2]
    # No leftover temp directories beside the scene.
    assert [p.name for p in small_scene.parent.iterdir()] == ["scene"]
    assert synthetic.read_scene_parameters(small_scene)["seed"] == 3


def test_colmap_model_parses(small_scene):
    model = read_model(small_scene / "map")
    assert list(model.cameras) == [1]
    camera = model.cameras[1]
    assert camera.model == "PINHOLE" and (camera.width, camera.height) == (320, 240)
    # Intrinsics scale with the image; principal point off-centre on purpose (COLMAP convention).
    np.testing.assert_allclose(camera.params, (260.0, 260.0, 161.15, 119.35))
    assert len(model.images) == 6 and len(model.points3D) == 0
    assert sorted(image.name for image in model.images.values()) == [f"map_{k:04d}.png" for k in range(6)]
    queries = load_dataset_queries(small_scene)
    assert [name for name, _ in queries] == [f"query_{j:04d}.png" for j in range(3)]
    assert queries[0][1] == Camera("PINHOLE", 320, 240, (235.0, 235.0, 159.45, 120.8))


def test_ground_truth_is_exact(small_scene, scene):
    model = read_model(small_scene / "map")
    for image in model.images.values():
        k = scene.map_names.index(image.name)
        np.testing.assert_allclose(image.camera_from_world, scene.map_camera_from_world[k], rtol=0, atol=1e-14)
    gt = load_queries_gt(small_scene / "queries_gt.txt")
    assert sorted(gt) == scene.query_names
    for j, name in enumerate(scene.query_names):
        np.testing.assert_allclose(invert_pose(gt[name]), scene.query_camera_from_world[j], rtol=0, atol=1e-14)
    # The written poses are the trajectory the generator meant: the first map camera sits on
    # the 1.2 m circle at 1.5 m height, heading 20 degrees off the outward direction, 8 down.
    intended = look_pose((1.2, 0.0, 1.5), np.radians(20), np.radians(8))
    np.testing.assert_allclose(invert_pose(scene.map_camera_from_world[0]), intended, atol=1e-12)


def test_same_seed_same_images_other_seed_differs(small_scene, tmp_path):
    again = generate_scene(tmp_path / "again", **SMALL)
    other = generate_scene(tmp_path / "other", **{**SMALL, "seed": 4})
    for name in ("map_0002.png", "query_0001.png"):
        first = cv2.imread(str(small_scene / "images" / name))
        assert np.array_equal(first, cv2.imread(str(again / "images" / name)))
        assert not np.array_equal(first, cv2.imread(str(other / "images" / name)))
    assert (small_scene / "queries_gt.txt").read_text() == (again / "queries_gt.txt").read_text()


def test_generation_replaces_atomically_and_failure_keeps_old(tmp_path, monkeypatch):
    out = tmp_path / "scene"
    generate_scene(out, num_map_frames=2, num_query_frames=1, width=160, height=120, seed=0)
    before = (out / "queries_gt.txt").read_text()
    calls = {"n": 0}
    real_imencode = cv2.imencode

    def failing_imencode(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full (simulated)")
        return real_imencode(*args, **kwargs)

    monkeypatch.setattr(synthetic.cv2, "imencode", failing_imencode)
    with pytest.raises(OSError, match="simulated"):
        generate_scene(out, num_map_frames=2, num_query_frames=1, width=160, height=120, seed=1)
    assert (out / "queries_gt.txt").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_refuses_bad_sizes(tmp_path):
    with pytest.raises(ValueError, match="at least 2 map frames"):
        generate_scene(tmp_path / "x", num_map_frames=1, num_query_frames=1)


# --- renderer geometry --------------------------------------------------------------------------
def test_points_on_planes_land_on_their_texture_in_two_views(scene):
    """3D points on a plane, projected with K and the written poses into a map view and a query
    view, land where the rendered image shows the texture at that point."""
    rng = np.random.default_rng(0)
    # Map view 1 and query 0 both look out at about 60-80 degrees: they overlap.
    views = [(scene.map_camera, scene.map_camera_from_world[1]), (scene.query_camera, scene.query_camera_from_world[0])]
    renders = [render_view(scene, camera, pose) for camera, pose in views]
    checked = 0
    errors, shifted_errors = [], []
    for index, plane in enumerate(scene.planes):
        width, height = plane.texture_size
        st = rng.uniform([4, 4], [width - 4, height - 4], size=(20000, 2))
        world = plane.world_point(st[:, 0], st[:, 1])
        expected = _bilinear(plane.texture, st - 0.5)  # texture content at the point
        visible = np.ones(len(st), bool)
        samples = []
        for (camera, pose), (image, depth, plane_index) in zip(views, renders):
            pixels, z = project(pose, camera.K, world)
            inside = (z > 0) & (pixels[:, 0] > 2) & (pixels[:, 1] > 2)
            inside &= (pixels[:, 0] < camera.width - 2) & (pixels[:, 1] < camera.height - 2)
            cols = np.clip(pixels[:, 0].astype(int), 0, camera.width - 1)
            rows = np.clip(pixels[:, 1].astype(int), 0, camera.height - 1)
            # Unoccluded, and away from plane borders: the whole 3x3 neighbourhood shows this plane.
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    inside &= plane_index[np.clip(rows + dr, 0, camera.height - 1), np.clip(cols + dc, 0, camera.width - 1)] == index
            visible &= inside
            samples.append((image, pixels))
        if visible.sum() < 20:
            continue
        checked += int(visible.sum())
        for image, pixels in samples:
            errors.append(np.abs(_bilinear(image, pixels[visible] - 0.5) - expected[visible]).mean(axis=1))
            # The same lookup with the half-pixel convention ignored.
            shifted_errors.append(np.abs(_bilinear(image, pixels[visible]) - expected[visible]).mean(axis=1))
    assert checked > 3000
    errors, shifted_errors = np.concatenate(errors), np.concatenate(shifted_errors)
    # Resampling twice costs a little (grey levels out of 255); a half-pixel slip costs much more.
    print("median grey-level error", np.median(errors), "with a half-pixel slip", np.median(shifted_errors))
    assert np.median(errors) < 1.5, np.median(errors)
    assert np.median(errors) < 0.5 * np.median(shifted_errors), (np.median(errors), np.median(shifted_errors))


def test_rendered_dots_sit_at_their_projections_subpixel():
    """Gaussian dots on an oblique plane: their image centroids match the projected dot centres
    to a few hundredths of a pixel (a half-pixel convention slip would show as 0.5 px)."""
    width, height = 600, 400
    texture = np.zeros((height, width, 3), np.uint8)
    centres = np.array([(x, y) for x in range(50, width, 100) for y in range(50, height, 100)], float) + 0.37
    yy, xx = np.mgrid[0:height, 0:width] + 0.5  # texture pixel centres, COLMAP convention
    blobs = np.zeros((height, width))
    for cx, cy in centres:
        blobs += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 2.5**2))
    texture[:] = np.clip(blobs * 250, 0, 255).astype(np.uint8)[..., None]
    plane = Plane("dots", np.array([-3.0, 1.0, 2.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]), 6.0, 4.0, texture)
    camera = Camera("PINHOLE", 640, 480, (510.0, 505.0, 331.7, 229.2))
    camera_from_world = invert_pose(look_pose((0.7, -3.2, 0.4), np.radians(80), np.radians(-8), np.radians(5)))
    image, _, plane_index = render_view(types.SimpleNamespace(planes=[plane]), camera, camera_from_world)
    gray = image[..., 0].astype(np.float64)
    pixels, _ = project(camera_from_world, camera.K, plane.world_point(centres[:, 0], centres[:, 1]))
    errors = []
    for u, v in pixels:
        if not (12 < u < camera.width - 12 and 12 < v < camera.height - 12):
            continue
        c0, r0 = int(u) - 9, int(v) - 9
        window = gray[r0 : r0 + 19, c0 : c0 + 19]
        weights = np.clip(window - 10, 0, None)
        rows, cols = np.mgrid[r0 : r0 + 19, c0 : c0 + 19] + 0.5
        centroid = np.array([(weights * cols).sum(), (weights * rows).sum()]) / weights.sum()
        errors.append(np.linalg.norm(centroid - (u, v)))
    assert len(errors) >= 10
    assert max(errors) < 0.1, errors


def test_depth_test_handles_occlusion(scene):
    """A wall point hidden behind a panel: its pixel shows the panel, at the panel's depth."""
    camera = scene.map_camera
    panel_index = next(i for i, p in enumerate(scene.planes) if p.name == "panel_0")
    panel = scene.planes[panel_index]
    width, height = panel.texture_size
    panel_centre = panel.world_point(np.array([width / 2]), np.array([height / 2]))[0]
    # A map camera that sees the panel centre.
    chosen = None
    for pose in scene.map_camera_from_world:
        pixel, z = project(pose, camera.K, panel_centre[None])
        if z[0] > 0 and 0 < pixel[0, 0] < camera.width and 0 < pixel[0, 1] < camera.height:
            chosen = pose
            break
    assert chosen is not None
    image, depth, plane_index = render_view(scene, camera, chosen)
    centre = invert_pose(chosen)[:3, 3]
    behind = centre + 5.0 * (panel_centre - centre)  # same ray, beyond the panel (inside the walls' reach)
    pixel_front, z_front = project(chosen, camera.K, panel_centre[None])
    pixel_behind, z_behind = project(chosen, camera.K, behind[None])
    np.testing.assert_allclose(pixel_front, pixel_behind, atol=1e-9)
    col, row = int(pixel_front[0, 0]), int(pixel_front[0, 1])
    assert plane_index[row, col] == panel_index
    assert abs(depth[row, col] - z_front[0]) < 0.01 < z_behind[0] - depth[row, col]


# --- synthetic maps -----------------------------------------------------------------------------
def test_synthetic_map_shapes_and_covisibility(tmp_path):
    m = synthetic_map(40, 3000, observations_per_point=4, seed=1, pixel_noise=0.0)
    assert (m.num_keyframes, m.num_points) == (40, 3000)
    assert m.points_descriptor.shape == (3000, 128) and m.points_descriptor.dtype == np.uint8
    norms = np.linalg.norm(m.points_descriptor.astype(float), axis=1)
    assert np.all((norms > 400) & (norms < 600))  # SIFT-like: L2 norm about 512
    tracks = m.track_lengths()
    assert tracks.min() >= 2 and 3.0 < tracks.mean() < 5.0
    for p in range(0, 3000, 97):
        keyframes = np.sort(m.point_keyframes(p))
        assert np.all(np.diff(keyframes) == 1)  # a run of consecutive keyframes
    # Observations are the exact projections (noise off) and inside the image.
    camera = m.cameras[0]
    for k in (0, 17, 39):
        points = m.keyframe_points(k)
        start, end = m.keyframe_obs_indptr[k : k + 2]
        pixels, z = project(invert_pose(m.keyframe_world_from_camera[k]), camera.K, m.points_xyz[points])
        assert np.all(z > 0)
        np.testing.assert_allclose(pixels, m.keyframe_obs_xy[start:end], atol=1e-3)
        assert np.all((pixels >= 0) & (pixels < [camera.width, camera.height]))
    m.save(tmp_path / "map")
    loaded = verify_map(tmp_path / "map")
    assert loaded.num_observations == m.num_observations


def test_synthetic_map_seeded_empty_and_bad_input():
    a = synthetic_map(10, 200, seed=5)
    b = synthetic_map(10, 200, seed=5)
    assert np.array_equal(a.points_xyz, b.points_xyz) and np.array_equal(a.points_descriptor, b.points_descriptor)
    empty = synthetic_map(5, 0)
    assert isinstance(empty, Map) and empty.num_points == 0 and empty.num_observations == 0
    with pytest.raises(ValueError, match="at least 2 keyframes"):
        synthetic_map(1, 10)
    with pytest.raises(ValueError, match="observations_per_point"):
        synthetic_map(10, 10, observations_per_point=1)


# --- the long robot recording -------------------------------------------------------------------
# 30 keyframes 0.2 m apart: 6 m of path, through the first corner (4 m from the start).
LONG_TINY = dict(num_keyframes=30, spacing=0.2, num_queries=5, width=160, height=120, seed=1)


@pytest.fixture(scope="module")
def long_tiny(tmp_path_factory):
    return synthetic.generate_long_sequence(tmp_path_factory.mktemp("long") / "sequence", **LONG_TINY)


def _centres_and_forward(camera_from_world):
    world_from_camera = np.array([invert_pose(T) for T in camera_from_world])
    return world_from_camera[:, :3, 3], world_from_camera[:, :3, 2]


def test_long_sequence_layout(long_tiny):
    for relative in ("map/cameras.txt", "map/images.txt", "map/points3D.txt", "queries_with_intrinsics.txt", "queries_gt.txt", "README.md"):
        assert (long_tiny / relative).is_file(), relative
    model = read_model(long_tiny / "map")
    assert len(model.images) == 30 and len(model.points3D) == 0
    assert model.cameras[1].params[0] == pytest.approx(synthetic.MAP_CAMERA[0] / 4)
    queries = load_dataset_queries(long_tiny)
    assert [name for name, _ in queries] == [f"query_{j:04d}.png" for j in range(5)]
    assert queries[0][1].params[0] == pytest.approx(synthetic.QUERY_CAMERA[0] / 4)  # another camera
    assert sorted(load_queries_gt(long_tiny / "queries_gt.txt")) == [name for name, _ in queries]
    images = sorted(p.name for p in (long_tiny / "images").iterdir())
    assert len(images) == 35
    for name in ("map_0000.png", "map_0029.png", "query_0004.png"):
        image = cv2.imread(str(long_tiny / "images" / name))
        assert image.shape == (120, 160, 3) and image.std() > 20
    # The second pass is lit differently: dimmer than the map pass.
    map_mean = np.mean([cv2.imread(str(long_tiny / "images" / f"map_{k:04d}.png")).mean() for k in range(0, 30, 6)])
    query_mean = np.mean([cv2.imread(str(long_tiny / "images" / f"query_{j:04d}.png")).mean() for j in range(5)])
    assert query_mean < 0.85 * map_mean
    assert synthetic.read_scene_parameters(long_tiny) == synthetic.long_sequence_parameters(**LONG_TINY)
    assert [p.name for p in long_tiny.parent.iterdir()] == ["sequence"]  # no temp folders left


def test_long_sequence_map_pass_is_a_dense_smooth_drive(long_tiny):
    model = read_model(long_tiny / "map")
    poses = np.array([image.camera_from_world for _, image in sorted(model.images.items())])
    centres, forward = _centres_and_forward(poses)
    steps = np.diff(centres, axis=0)
    # Frames are `spacing` apart along the driven path (chords of the corner: a hair shorter).
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), LONG_TINY["spacing"], rtol=2e-3)
    # Looking forward: the optical axis within a few degrees of the direction of travel, level.
    along = np.einsum("ij,ij->i", forward[:-1, :2] / np.linalg.norm(forward[:-1, :2], axis=1, keepdims=True), steps[:, :2])
    assert np.all(along / np.linalg.norm(steps[:, :2], axis=1) > np.cos(np.radians(3)))
    assert np.all(np.abs(np.degrees(np.arcsin(forward[:, 2]))) < 3)
    np.testing.assert_allclose(centres[:, 2], synthetic.MAP_HEIGHT, atol=0.006)
    # Yaw turns smoothly: at most the step over the tightest radius (the corner, less the weave),
    # and the path does turn the first corner left.
    yaw = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    _, amplitude, wavelength = synthetic.MAP_WEAVE
    curvature = 1 / (synthetic.CORRIDOR_RADIUS - amplitude) + amplitude * (2 * np.pi / wavelength) ** 2
    assert np.max(np.abs(np.diff(yaw))) <= 1.05 * LONG_TINY["spacing"] * curvature
    assert np.degrees(yaw[-1] - yaw[0]) > 30
    # Inside the corridor, between the block and the hall's walls.
    x, y = np.abs(centres[:, 0]), np.abs(centres[:, 1])
    assert np.all((x < synthetic.HALL_X - 1) & (y < synthetic.HALL_Y - 1) & ((x > synthetic.BLOCK_X + 1) | (y > synthetic.BLOCK_Y + 1)))


def test_long_sequence_query_pass_is_another_pass_over_the_same_ground(long_tiny):
    model = read_model(long_tiny / "map")
    map_centres, _ = _centres_and_forward([image.camera_from_world for image in model.images.values()])
    gt = load_queries_gt(long_tiny / "queries_gt.txt")  # world_from_camera
    query_centres = np.array([T[:3, 3] for T in gt.values()])
    distance = np.linalg.norm(query_centres[:, None] - map_centres[None], axis=2).min(axis=1)
    # Not the map's frames (another height and path), but near them: every query has map frames to find.
    assert np.all(distance > 0.08) and np.all(distance < 1.0)
    np.testing.assert_allclose(query_centres[:, 2], synthetic.QUERY_HEIGHT, atol=0.051)


def test_long_sequence_deterministic_for_a_seed(tmp_path):
    small = dict(num_keyframes=40, spacing=0.1, num_queries=6, seed=5)
    first = synthetic.long_sequence_poses(**small)
    again = synthetic.long_sequence_poses(**small)
    other = synthetic.long_sequence_poses(**{**small, "seed": 6})
    for a, b, c in zip(first, again, other):
        assert np.array_equal(a, b) and not np.array_equal(a, c)
    # The images too: the same bytes for the same seed and size.
    tiny = dict(num_keyframes=3, spacing=0.1, num_queries=1, width=64, height=48, seed=5)
    one = synthetic.generate_long_sequence(tmp_path / "one", **tiny)
    two = synthetic.generate_long_sequence(tmp_path / "two", **tiny)
    for name in ("map_0002.png", "query_0000.png"):
        assert (one / "images" / name).read_bytes() == (two / "images" / name).read_bytes()
    assert (one / "queries_gt.txt").read_text() == (two / "queries_gt.txt").read_text()


def test_long_sequence_cached_by_parameters_and_cli(tmp_path, monkeypatch, capsys):
    import json

    from hierloc.bench.cli import main

    monkeypatch.setenv("HIERLOC_CACHE", str(tmp_path / "cache"))
    argv = ["synthetic", "--keyframes", "3", "--spacing", "0.1", "--queries", "1", "--width", "64", "--height", "48"]
    assert main(argv) == 0
    made = json.loads(capsys.readouterr().out)
    assert made["generated"] and made["dataset"] == str(tmp_path / "cache" / "synthetic" / "long-3kf-0.1m-1q-64x48-seed0")
    assert len(list((tmp_path / "cache" / "synthetic" / "long-3kf-0.1m-1q-64x48-seed0" / "images").iterdir())) == 4
    assert main(argv) == 0  # the same parameters: kept, not rendered again
    assert not json.loads(capsys.readouterr().out)["generated"]
    out = tmp_path / "elsewhere"
    assert main(["synthetic", str(out), *argv[1:], "--seed", "2"]) == 0
    path, _, generated = synthetic.ensure_long_sequence(out, num_keyframes=3, spacing=0.1, num_queries=1, width=64, height=48, seed=2)
    assert not generated and synthetic.read_scene_parameters(path)["seed"] == 2


def test_long_sequence_refuses_bad_sizes():
    with pytest.raises(ValueError, match="at least 2 keyframes"):
        synthetic.build_long_scene(num_keyframes=1, num_queries=1, width=64, height=48)
