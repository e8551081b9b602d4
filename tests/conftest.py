"""Shared fixtures and helpers (tests import nothing from each other; helpers live here).

Real data lives in ../shared/data (or $HIERLOC_DATA); tests that need it
skip with the reason when it is absent, and fail instead when HIERLOC_REQUIRE_DATA=1 (CI)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from hierloc.config import load_profile
from hierloc.features import SiftExtractor
from hierloc.geometry import invert_pose
from hierloc.map import Map

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("HIERLOC_DATA", REPO.parent / "shared" / "data"))


def _require(path: Path) -> Path:
    if path.exists():
        return path
    reason = f"real data not found at {path} (set HIERLOC_DATA or lay ../shared/data beside the repo)"
    if os.environ.get("HIERLOC_REQUIRE_DATA") == "1":
        pytest.fail(f"HIERLOC_REQUIRE_DATA=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return _require(DATA)


@pytest.fixture(scope="session")
def dataset():
    """dataset("templering") -> Path to that folder of the shared data, or skip/fail."""

    def get(name: str) -> Path:
        return _require(DATA / name)

    return get


# Tests that use these fixtures need ../shared/data: they get the ``data`` marker at collection,
# so that ``-m "not data"`` deselects them (a marker added inside a fixture comes too late).
DATA_FIXTURES = {"data_dir", "dataset"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if DATA_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.data)


def build_synthetic_map(num_map_frames=16, num_query_frames=4, seed=0):
    """Map from rendered views with known depth: each SIFT keypoint back-projected through the
    depth buffer is a 3D point; it is also observed in the next keyframe where it projects
    visibly (so neighbouring keyframes share points and clustering has work to do).
    Returns (map, [(query image, camera, world_from_camera)])."""
    from hierloc.synthetic import build_scene, render_view

    scene = build_scene(num_map_frames, num_query_frames, seed=seed)
    camera = scene.map_camera
    extractor = SiftExtractor(load_profile("default").features)
    K = camera.K
    depths, xyz, descriptors, obs_keyframe, obs_point, obs_xy = [], [], [], [], [], []
    camera_from_world = scene.map_camera_from_world
    for k in range(num_map_frames):
        image, depth, _ = render_view(scene, camera, camera_from_world[k], scene.map_lighting[k])
        depths.append(depth)
        features = extractor(image, camera)
        u, v = features.keypoints[:, 0], features.keypoints[:, 1]
        col = np.clip(u.astype(int), 1, camera.width - 2)
        row = np.clip(v.astype(int), 1, camera.height - 2)
        z = depth[row, col]
        patch = np.stack([depth[row + dr, col + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
        smooth = np.isfinite(z) & (np.ptp(patch, axis=0) < 0.02 * z)  # no depth edge under it
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1)
        points_camera = rays[smooth] * z[smooth, None]
        world_from_camera = invert_pose(camera_from_world[k])
        points_world = points_camera @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
        first = sum(len(p) for p in xyz)
        xyz.append(points_world)
        descriptors.append(features.descriptors[smooth])
        obs_keyframe.append(np.full(len(points_world), k))
        obs_point.append(first + np.arange(len(points_world)))
        obs_xy.append(features.keypoints[smooth])
    xyz_all = np.concatenate(xyz)
    # Second observation in the next keyframe, where the point is visible there (depth test).
    for k in range(num_map_frames):
        nxt = (k + 1) % num_map_frames
        first = int(np.concatenate(obs_point[:k]).size) if k else 0
        ids = first + np.arange(len(xyz[k]))
        pc = xyz[k] @ camera_from_world[nxt][:3, :3].T + camera_from_world[nxt][:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        inside = (pc[:, 2] > 0.1) & (uv[:, 0] >= 1) & (uv[:, 0] < camera.width - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < camera.height - 1)
        uv_in, ids_in, z_in = uv[inside], ids[inside], pc[inside, 2]
        visible = np.abs(depths[nxt][uv_in[:, 1].astype(int), uv_in[:, 0].astype(int)] - z_in) < 0.01 * z_in
        obs_keyframe.append(np.full(visible.sum(), nxt))
        obs_point.append(ids_in[visible])
        obs_xy.append(uv_in[visible])
    map = Map.from_observations(
        scene.map_names,
        [camera],
        np.zeros(num_map_frames, np.int32),
        np.array([invert_pose(T) for T in camera_from_world]),
        xyz_all,
        np.concatenate(descriptors),
        np.concatenate(obs_keyframe),
        np.concatenate(obs_point),
        np.concatenate(obs_xy),
        # every observation carries its point's descriptor (the render has one per keypoint)
        obs_descriptor=np.concatenate(descriptors)[np.concatenate(obs_point)],
        metadata={"local_descriptor": {"kind": "rootsift" if extractor.config.root_sift else "sift"}},
    )
    queries = []
    for j in range(num_query_frames):
        image, _, _ = render_view(scene, scene.query_camera, scene.query_camera_from_world[j], scene.query_lighting[j])
        queries.append((image, scene.query_camera, invert_pose(scene.query_camera_from_world[j])))
    return map, queries


@pytest.fixture(scope="session", name="build_synthetic_map")
def build_synthetic_map_fixture():
    """:func:`build_synthetic_map`, for tests and module fixtures."""
    return build_synthetic_map


@pytest.fixture
def run_hierloc(capsys):
    """``run_hierloc("replay", "--map", path, ...)`` -> (status, stdout, stderr) of the ``hierloc``
    command line run in-process; arguments are str()'d (paths may be given as they are)."""
    from hierloc.cli import main

    def run(*argv):
        capsys.readouterr()  # what came before is not this command's
        status = main([str(a) for a in argv])
        captured = capsys.readouterr()
        return status, captured.out, captured.err

    return run
