"""Helpers the tests share (not fixtures: those are in conftest.py). Tests import from here,
never from conftest or from another test module."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np

from hierloc.config import DeviceConfig, GovernorSetting, MatchingCost, load_profile
from hierloc.features import SiftExtractor
from hierloc.geometry import Camera, invert_pose, pose_matrix
from hierloc.localize.retrieval import ModelInfo, fit_pca, project
from hierloc.map import MANIFEST, MANIFEST_CHECKSUM, Map
from hierloc.map import schema as map_schema

REPO = Path(__file__).resolve().parents[1]


def build_synthetic_map(num_map_frames=16, num_query_frames=4, seed=0):
    """Map from rendered views with known depth: each SIFT keypoint back-projected through the
    depth buffer is a 3D point; it is also observed in the next keyframe where it projects
    visibly (so neighbouring keyframes share points and clustering has work to do).
    Returns (map, [(query image, camera, world_from_camera)])."""
    from hierloc.tools.synthetic import build_scene, render_view

    scene = build_scene(num_map_frames, num_query_frames, seed=seed)
    camera = scene.map_camera
    extractor = SiftExtractor(load_profile("default").map_features())  # a map's features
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


def small_map(seed: int = 0, num_points: int = 30, freak: bool = True) -> Map:
    rng = np.random.default_rng(seed)
    cameras = [Camera("PINHOLE", 640, 480, (500.0, 501.0, 320.5, 240.5)), Camera("SIMPLE_PINHOLE", 320, 240, (250.0, 160.0, 120.0))]
    num_keyframes = 4
    poses = np.stack([pose_matrix(np.eye(3), [0.1 * k, 0.0, 0.0]) for k in range(num_keyframes)])
    obs_keyframe, obs_point = [], []
    for p in range(num_points):
        seen = rng.choice(num_keyframes, size=int(rng.integers(2, num_keyframes + 1)), replace=False)
        obs_keyframe += list(seen)
        obs_point += [p] * len(seen)
    optional = {}
    if freak:
        optional["points_freak"] = rng.integers(0, 256, (num_points, 64), dtype=np.uint8)
    optional["keyframe_global_descriptors"] = rng.standard_normal((num_keyframes, 16)).astype(np.float32)
    optional["pca_mean"] = rng.standard_normal(16).astype(np.float32)
    optional["pca_components"] = rng.standard_normal((16, 8)).astype(np.float32)
    optional["keyframe_global_pca"] = rng.standard_normal((num_keyframes, 8)).astype(np.float32)
    return Map.from_observations(
        keyframe_names=[f"images/frame {k:03d}.png" for k in range(num_keyframes)],
        cameras=cameras,
        keyframe_camera=np.array([0, 0, 1, 0], dtype=np.int32),
        keyframe_world_from_camera=poses,
        points_xyz=rng.standard_normal((num_points, 3)) + [0, 0, 5],
        points_descriptor=rng.integers(0, 256, (num_points, 128), dtype=np.uint8),
        obs_keyframe=np.array(obs_keyframe),
        obs_point=np.array(obs_point),
        obs_xy=rng.uniform(0, 320, (len(obs_point), 2)),
        units="metres",
        metadata={"note": "test"},
        descriptor="rootsift",  # random bytes, matched by the default profile's RootSIFT
        **optional,
    )


def assert_same(a: Map, b: Map) -> None:
    assert a.keyframe_names == b.keyframe_names
    assert a.cameras == b.cameras
    assert a.units == b.units
    assert sorted(a.arrays) == sorted(b.arrays)
    for name in a.arrays:
        assert a.arrays[name].dtype == b.arrays[name].dtype, name
        np.testing.assert_array_equal(np.asarray(a.arrays[name]), np.asarray(b.arrays[name]), err_msg=name)


def rewrite_array(path, name: str, array: np.ndarray) -> None:
    """Replace one array file and make the manifest agree, so only the content check can catch it."""
    file = path / f"{name}.npy"
    with open(file, "wb") as handle:
        np.save(handle, array, allow_pickle=False)
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["arrays"][name].update(
        bytes=file.stat().st_size,
        shape=list(array.shape),
        dtype=str(array.dtype),
        sha256=hashlib.sha256(file.read_bytes()).hexdigest(),
    )
    write_manifest(path, manifest)


def write_manifest(path, manifest: dict) -> None:
    """Write a changed manifest with its own checksum updated (as a careful forger would)."""
    manifest[MANIFEST_CHECKSUM] = map_schema.manifest_checksum(manifest)
    (path / MANIFEST).write_text(json.dumps(manifest))


def device():
    """A made-up device: SIFT 5 + 100 ms/Mpx beside a 10 ms network; matching 1 + 2 ms per
    million keypoint x point pairs; PnP 1 + 10 ms per million match x iterations."""
    settings = [
        GovernorSetting(
            10, 3.0, 640, 2000, 0, 10000, recall=0.9, keypoints=2000, working_mpixels=0.3072, places_tried=1, place_points=5000, matches=300
        ),
        GovernorSetting(
            5, 9.0, 480, 1000, 1, 1000, recall=0.8, keypoints=1000, working_mpixels=0.1728, places_tried=1, place_points=3000, matches=150
        ),
        GovernorSetting(
            5, 9.0, 320, 1000, 1, 1000, recall=0.6, keypoints=800, working_mpixels=0.0768, places_tried=1, place_points=3000, matches=100
        ),
    ]
    return DeviceConfig(
        name="test",
        source="unit test",
        network_ms=10.0,
        features_base_ms=5.0,
        features_per_mpixel_ms=100.0,
        clustering_ms=0.5,
        matching=[MatchingCost(3.0, 1.0, 2.0), MatchingCost(9.0, 0.5, 2.5)],
        pnp_base_ms=1.0,
        pnp_per_mmatch_iteration_ms=10.0,
        settings=settings,
    )


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def drop_folder_service(localizer, camera, watch, out=None, latest=None, done=None, delete=False, poll_s=0.001, **kwargs):
    """A :class:`hierloc.serve.service.Service` on a drop folder with a JSON-lines log and/or a latest
    file: the sources and outputs ``hierloc serve --watch DIR --out F --latest L`` builds."""
    from hierloc.serve.service import Service
    from hierloc.serve.sources import FolderSource
    from hierloc.stream.outputs import JsonlOutput, LatestOutput

    profile = getattr(localizer, "profile", None)
    limit = {"max_pixels": profile.features.max_image_pixels} if profile is not None else {}
    source = FolderSource(Path(watch), done, delete, poll_s, **limit)
    outputs = ([JsonlOutput(out)] if out is not None else []) + ([LatestOutput(latest)] if latest is not None else [])
    return Service(localizer, camera, source, outputs, **kwargs)


# --- ROS bags (issue 20) -------------------------------------------------------------------------
def BagWriter(path, kind: str):
    """A small bag for a test (:class:`hierloc.formats.bagwriter.BagWriter`: rosbags' writers)."""
    from hierloc.formats.bagwriter import BagWriter as Writer

    return Writer(path, kind)


def colmap_dataset_frames(dataset: Path, names=None) -> list:
    """``[(name, world_from_camera, Camera)]`` of a dataset folder's map images (its COLMAP model)."""
    from hierloc.formats.colmap import read_model

    model = read_model(dataset / "map")
    frames = [(im.name, im.world_from_camera, model.cameras[im.camera_id]) for _, im in sorted(model.images.items())]
    return [f for f in frames if names is None or f[0] in names]


# --- small images and cameras of the fault tests -------------------------------------------------
CAMERA = "PINHOLE 64 48 50 50 32 24"  # the camera of texture()'s images


def texture(seed=0, size=(48, 64)) -> np.ndarray:
    """A blurred random image (SIFT finds keypoints on it)."""
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, size, dtype=np.uint8), (3, 3), 0)


def write_png(path, image=None) -> None:
    """``image`` (default: :func:`texture`) as a PNG at ``path`` (a bytes path too: OpenCV never sees a path)."""
    import cv2

    ok, data = cv2.imencode(".png", texture() if image is None else image)
    assert ok
    with open(path, "wb") as handle:
        handle.write(data.tobytes())


def mutate_bytes(rng, data: bytes) -> bytes:
    """A seeded fuzz mutation of ``data`` (``rng``: a ``random.Random``): bits flipped, truncated, or a run overwritten."""
    data = bytearray(data)
    action = rng.randrange(3)
    if action == 0 and data:  # flip 1-8 bits
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
    elif action == 1:  # truncate
        del data[rng.randrange(len(data) + 1) :]
    else:  # overwrite a run with random bytes
        start = rng.randrange(len(data) + 1)
        data[start : start + rng.randint(1, 64)] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    return bytes(data)


# --- a real headless browser (issue 30: the map view, report.html) -------------------------------------
def require_chromium() -> str:
    """Debian's chromium, or skip with the reason (fail under ``HIERLOC_REQUIRE_BROWSER=1``, as CI sets)."""
    import pytest

    from hierloc.bench.view import find_chromium

    chromium = find_chromium()
    if chromium is None:
        reason = "chromium not found (apt-get install chromium) for the browser test"
        if os.environ.get("HIERLOC_REQUIRE_BROWSER") == "1":
            pytest.fail(f"HIERLOC_REQUIRE_BROWSER=1 but {reason}")
        pytest.skip(reason)
    return chromium


def screenshot(html: Path, png: Path, size=(1200, 800)) -> str:
    """Draw ``html`` in headless chromium into ``png``; return the browser's log (the page's console).
    ``HIERLOC_SCREENSHOTS=DIR`` keeps a copy there (the README's images in docs/images/ are made so)."""
    from hierloc.bench.view import chromium_command

    chromium = require_chromium()
    profile = png.with_suffix(".profile")
    command = chromium_command(
        chromium,
        f"--user-data-dir={profile}",
        f"--window-size={size[0]},{size[1]}",
        "--virtual-time-budget=20000",  # virtual time: the page's timers run to completion before the shot
        "--enable-logging=stderr",
        "--v=0",
        "--hide-scrollbars",
        f"--screenshot={png}",
        html.resolve().as_uri(),
    )
    done = subprocess.run(command, capture_output=True, text=True, timeout=180)
    assert png.exists(), f"no screenshot (chromium exit {done.returncode}): {done.stderr[-500:]}"
    keep = os.environ.get("HIERLOC_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(png, Path(keep) / png.name)
    return done.stderr


def plot_area_drawn(png: Path) -> float:
    """Share of the plot area (the middle of the page) that is neither background nor white."""
    import cv2

    image = cv2.imread(str(png))
    h, w = image.shape[:2]
    middle = image[h // 5 : 4 * h // 5, w // 5 : 4 * w // 5].astype(int)
    background = np.array([246, 236, 229])  # plotly's scene background #E5ECF6, BGR
    far = (np.abs(middle - background).sum(axis=2) > 40) & (middle.sum(axis=2) < 3 * 245)
    return float(far.mean())


def scene_share(png: Path) -> float:
    """Share of the page in plotly's 3D scene background (#E5ECF6, WebGL's clear colour): 0 when no
    3D scene was drawn (a blank page, a failed WebGL context, a page of tables and PNGs only)."""
    import cv2

    image = cv2.imread(str(png)).astype(int)
    return float((np.abs(image - np.array([246, 236, 229])).sum(axis=2) < 12).mean())


def external_urls(html: str) -> list[str]:
    """http(s) URLs that a script, link, img or iframe tag would load."""
    tags = re.findall(r"<(?:script|link|img|iframe)\b[^>]*>", html, flags=re.IGNORECASE)
    return [url for tag in tags for url in re.findall(r"(?:src|href)\s*=\s*[\"']?(https?://[^\"'\s>]+)", tag, flags=re.IGNORECASE)]


# --- tiny maps with chosen global descriptors (retrieval and map-scale tests) -------------------
def tiny_map(num_keyframes: int) -> Map:
    camera = Camera.from_string("PINHOLE 640 480 500 500 320 240")
    poses = np.repeat(np.eye(4)[None], num_keyframes, axis=0)
    num_points = 2
    return Map.from_observations(
        keyframe_names=[f"k{i}.png" for i in range(num_keyframes)],
        cameras=[camera],
        keyframe_camera=np.zeros(num_keyframes, np.int32),
        keyframe_world_from_camera=poses,
        points_xyz=np.zeros((num_points, 3)),
        points_descriptor=np.zeros((num_points, 128), np.uint8),
        obs_keyframe=np.zeros(0, np.int64),
        obs_point=np.zeros(0, np.int64),
        obs_xy=np.zeros((0, 2), np.float32),
    )


def map_with_descriptors(descriptors: np.ndarray, pca_dim: int, space: str = "space-a") -> Map:
    m = tiny_map(len(descriptors))
    mean, components = fit_pca(descriptors, pca_dim)
    m = m.with_arrays(
        keyframe_global_descriptors=descriptors,
        pca_mean=mean,
        pca_components=components,
        keyframe_global_pca=project(descriptors, mean, components),
    )
    m.metadata["global_descriptor"] = {"model": "stub", "dim": descriptors.shape[1], "descriptor_space": space}
    return m


class Counting:
    """A callable (an extractor) wrapped, recording each call's keyword arguments (``resize_max``, ...)."""

    def __init__(self, inner):
        self.inner = inner
        self.calls = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __call__(self, *args, **kwargs):
        self.calls.append(kwargs)
        return self.inner(*args, **kwargs)


class StubModel:
    """Stands in for the retrieval network: returns a chosen descriptor (``next``)."""

    def __init__(self, dim: int):
        self.info = ModelInfo(Path("stub.onnx"), "stub", "0" * 64, dim, "space-a", "image", "descriptor", {})
        self.dim = dim
        self.next = np.zeros(dim, np.float32)

    def __call__(self, image):
        return self.next
