"""Synthetic scenes with exact ground truth: the built-in demo and large maps for scale tests.

:func:`generate_scene` renders a room of textured planes (four walls, floor, ceiling and a few
free-standing panels that occlude the walls) seen by two camera trajectories: a *map* trajectory
and a *query* trajectory that runs closer to the walls, at other heights, with another camera and
other lighting (warmer, darker, gamma, different soft shadows, more noise). It writes the layout
of every dataset in ``../shared/data`` (images/, a COLMAP text model with known poses and no 3D
points, queries_with_intrinsics.txt, queries_gt.txt), so every loader and tool serves it unchanged.

Rendering is exact for the pixel convention of :mod:`hierloc.geometry`: each plane is drawn from
its texture by ``cv2.warpPerspective`` with the plane-induced homography, with the half-pixel
shifts of OpenCV's pixel indices made explicit, and a per-pixel depth test picks the nearest plane.
A 3D point on a plane therefore projects (with ``K`` and the written pose) onto the pixel where its
texture content appears, to OpenCV's interpolation precision (1/32 pixel).

:func:`generate_long_sequence` renders, in the same layout, a robot's dense recording at the scale
the shared datasets do not reach: a ring corridor (a hall around a central block, the same textured
planes), a map pass of 1,000 forward-looking frames 7.5 cm apart over two laps, and a second pass
for queries (another path, camera, height and lighting); :func:`ensure_long_sequence` keeps one
made with the same parameters (scene.json), as the demo's cache does.

:func:`synthetic_map` builds a map of any size directly (no rendering): keyframes along a
trajectory, each point seen by a few consecutive keyframes, random SIFT-like descriptors.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .atomic import write_bytes_atomic, write_json_atomic, write_text_atomic
from .formats.colmap import ColmapImage, ColmapModel, write_model
from .formats.queries import format_pose, write_queries_gt, write_query_list
from .geometry import Camera, invert_pose, pose_from_qt, pose_matrix, rotmat_to_qvec
from .log import get_logger

log = get_logger("synthetic")

GENERATOR_VERSION = 1

#: Map and query cameras differ on purpose (a different device), and their principal points are
#: off-centre so that a half-pixel mistake anywhere shows up as a bias.
MAP_CAMERA = (520.0, 520.0, 322.3, 238.7)
QUERY_CAMERA = (470.0, 470.0, 318.9, 241.6)

# Room extent in metres: x in [-5, 5], y in [-4, 4], z (up) in [0, 3].
ROOM_X, ROOM_Y, ROOM_Z = 5.0, 4.0, 3.0
TEXTURE_PIXELS_PER_METRE = 150.0


# --- scene description ------------------------------------------------------------------------
@dataclass
class Plane:
    """A textured rectangle: texture pixel (s, t) (COLMAP convention, edges at 0 and size) lies
    at ``origin + s * u_step + t * v_step`` in the world."""

    name: str
    origin: np.ndarray  # world point of the texture's top-left corner
    u_axis: np.ndarray  # unit vector along texture columns
    v_axis: np.ndarray  # unit vector along texture rows
    u_length: float  # metres
    v_length: float
    texture: np.ndarray  # uint8 HxWx3 (BGR)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u_axis, self.v_axis)

    @property
    def texture_size(self) -> tuple[int, int]:
        return self.texture.shape[1], self.texture.shape[0]

    def texture_to_world(self) -> np.ndarray:
        """3x3 matrix mapping homogeneous texture coordinates (s, t, 1) to world points."""
        width, height = self.texture_size
        return np.column_stack([self.u_axis * (self.u_length / width), self.v_axis * (self.v_length / height), self.origin])

    def world_point(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        st1 = np.stack([np.asarray(s, float), np.asarray(t, float), np.ones_like(s, dtype=float)], axis=-1)
        return st1 @ self.texture_to_world().T


@dataclass
class Lighting:
    """Illumination of one image: world-space soft shadows, then image-space effects."""

    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per channel (B, G, R): exposure and tint
    gamma: float = 1.0
    shadows: list[tuple[tuple[float, float, float], float, float, float]] = field(default_factory=list)
    # each shadow: (unit normal n, offset b, softness in metres, strength): points with n.X > b
    # are darkened by up to `strength`, with a sigmoid edge of width `softness`.
    gradient: tuple[float, float] = (0.0, 0.0)  # image-space linear ramp: (angle rad, amplitude)
    noise_sigma: float = 0.0  # grey levels
    noise_seed: int = 0


@dataclass
class Scene:
    planes: list[Plane]
    map_camera: Camera
    query_camera: Camera
    map_names: list[str]
    map_camera_from_world: np.ndarray  # Nx4x4, exactly what the COLMAP model says
    query_names: list[str]
    query_camera_from_world: np.ndarray  # Mx4x4, exactly what queries_gt.txt says
    map_lighting: list[Lighting]
    query_lighting: list[Lighting]
    seed: int


# --- textures ---------------------------------------------------------------------------------
_GLYPHS = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#&%@+"
_FONTS = [
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
]


def _multiscale_noise(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Sum of upsampled random fields, coarse to fine: float32 in about [-1, 1]."""
    field_ = np.zeros((height, width), np.float32)
    for cell, weight in ((160, 0.5), (60, 0.3), (20, 0.15), (6, 0.08)):
        small = rng.standard_normal((max(2, height // cell + 2), max(2, width // cell + 2))).astype(np.float32)
        field_ += weight * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return field_


def make_texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A non-repetitive texture rich in SIFT features: noise, blobs, rectangles, strokes, text."""
    base_colour = rng.uniform(70, 190, size=3).astype(np.float32)
    noise = _multiscale_noise(rng, height, width)
    tint = rng.uniform(0.5, 1.0, size=3).astype(np.float32) * 60.0
    image = np.clip(base_colour + noise[..., None] * tint, 0, 255).astype(np.uint8)
    area = width * height / TEXTURE_PIXELS_PER_METRE**2  # square metres

    def colour():
        return tuple(int(c) for c in rng.integers(0, 256, size=3))

    # Counts per square metre; sizes in texture pixels (150 px = 1 m).
    for _ in range(int(5 * area)):
        x, y = rng.integers(0, width), rng.integers(0, height)
        w, h = rng.integers(8, 90, size=2)
        filled = rng.random() < 0.7
        cv2.rectangle(image, (int(x), int(y)), (int(x + w), int(y + h)), colour(), -1 if filled else int(rng.integers(1, 4)))
    for _ in range(int(7 * area)):
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        axes = (int(rng.integers(3, 40)), int(rng.integers(3, 40)))
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour(), -1, cv2.LINE_AA)
    for _ in range(int(3 * area)):
        count = int(rng.integers(3, 7))
        start = rng.integers(0, [width, height])
        points = start + np.cumsum(rng.integers(-40, 41, size=(count, 2)), axis=0)
        cv2.polylines(image, [points.astype(np.int32).reshape(-1, 1, 2)], False, colour(), int(rng.integers(1, 5)), cv2.LINE_AA)
    for _ in range(int(2.5 * area)):
        text = "".join(rng.choice(list(_GLYPHS), size=int(rng.integers(2, 7))))
        origin = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        font = _FONTS[int(rng.integers(len(_FONTS)))]
        cv2.putText(image, text, origin, font, float(rng.uniform(0.5, 1.6)), colour(), int(rng.integers(1, 3)), cv2.LINE_AA)
    # A little blur keeps the hard drawn edges from aliasing when a far wall is minified.
    return cv2.GaussianBlur(image, (0, 0), 0.7)


def _room_planes(rng: np.random.Generator) -> list[Plane]:
    X, Y, Z = ROOM_X, ROOM_Y, ROOM_Z
    down = np.array([0.0, 0.0, -1.0])
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    # (name, top-left corner, u axis, v axis, u length, v length); u runs left to right as seen
    # from inside the room, so text on the walls reads the right way round.
    layout = [
        ("wall_north", (-X, Y, Z), ex, down, 2 * X, Z),
        ("wall_south", (X, -Y, Z), -ex, down, 2 * X, Z),
        ("wall_east", (X, Y, Z), -ey, down, 2 * Y, Z),
        ("wall_west", (-X, -Y, Z), ey, down, 2 * Y, Z),
        ("floor", (-X, Y, 0.0), ex, -ey, 2 * X, 2 * Y),
        ("ceiling", (-X, -Y, Z), ex, ey, 2 * X, 2 * Y),
    ]
    # Free-standing panels between the trajectories and the walls: they occlude the walls and
    # add depth discontinuities. (centre x, centre y, width, bottom, top), each facing the centre.
    for i, (cx, cy, width, bottom, top) in enumerate([(3.1, 1.5, 1.6, 0.3, 2.2), (-2.9, -2.0, 1.4, 0.0, 1.9), (-0.8, 3.0, 1.8, 0.5, 2.5)]):
        towards_viewer = np.array([-cx, -cy, 0.0]) / np.hypot(cx, cy)
        u_axis = np.cross(-towards_viewer, [0.0, 0.0, 1.0])  # the viewer's right, as in look_pose
        origin = np.array([cx, cy, top]) - u_axis * width / 2
        layout.append((f"panel_{i}", tuple(origin), u_axis, down, width, top - bottom))
    planes = []
    for name, origin, u_axis, v_axis, u_length, v_length in layout:
        width = int(round(u_length * TEXTURE_PIXELS_PER_METRE))
        height = int(round(v_length * TEXTURE_PIXELS_PER_METRE))
        planes.append(
            Plane(
                name,
                np.array(origin, float),
                np.array(u_axis, float),
                np.array(v_axis, float),
                float(u_length),
                float(v_length),
                make_texture(rng, width, height),
            )
        )
    return planes


# --- cameras and trajectories -----------------------------------------------------------------
def look_pose(position, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """world_from_camera of a camera at ``position`` heading ``yaw`` (radians from +x towards +y),
    tilted down by ``pitch`` and rolled by ``roll`` about its optical axis (world z is up)."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return pose_matrix(np.column_stack([right, down, forward]), position)


def _exact_pose(world_from_camera: np.ndarray) -> np.ndarray:
    """camera_from_world as it reads back from the text we write, so the images are rendered
    with exactly the pose the ground truth files state (to the last bit)."""
    values = [float(v) for v in format_pose(invert_pose(world_from_camera)).split()]
    return pose_from_qt(values[:4], values[4:])


def _trajectories(rng: np.random.Generator, num_map: int, num_query: int):
    map_poses = []
    for k in range(num_map):
        phi = 2 * np.pi * k / num_map
        position = (1.2 * np.cos(phi), 1.2 * np.sin(phi), 1.5)
        # Looking outwards and a little along the path: consecutive views overlap with parallax.
        map_poses.append(_exact_pose(look_pose(position, phi + np.radians(20), np.radians(8))))
    query_poses = []
    for j in range(num_query):
        phi = 2 * np.pi * (j + 0.5) / num_query + rng.uniform(-0.05, 0.05)
        radius = 1.8 + 0.25 * np.sin(3 * phi)
        position = (radius * np.cos(phi), radius * np.sin(phi), 1.5 + 0.35 * np.sin(2 * phi + 1.0))
        yaw = phi + np.radians(20 + rng.uniform(-10, 10))
        pitch = np.radians(8 + rng.uniform(-5, 5))
        roll = np.radians(rng.uniform(-4, 4))
        query_poses.append(_exact_pose(look_pose(position, yaw, pitch, roll)))
    return np.array(map_poses), np.array(query_poses)


def _lightings(rng: np.random.Generator, num_map: int, num_query: int, seed: int):
    window = ((0.6, 0.8, 0.0), 1.0, 0.6, 0.18)  # a faint shadow over part of the room, daytime
    map_lighting = [
        Lighting(gain=(1.0, 1.0, 1.0), gamma=1.0, shadows=[window], noise_sigma=1.5, noise_seed=seed * 7919 + k) for k in range(num_map)
    ]
    evening = [((-0.8, 0.6, 0.0), 0.5, 0.4, 0.45), ((0.0, -0.6, 0.8), 0.9, 0.3, 0.3)]
    query_lighting = []
    for j in range(num_query):
        exposure = rng.uniform(0.8, 0.95)
        query_lighting.append(
            Lighting(
                gain=(0.8 * exposure, 0.95 * exposure, 1.08 * exposure),  # warm tungsten light (BGR)
                gamma=1.25,
                shadows=evening,
                gradient=(float(rng.uniform(0, 2 * np.pi)), 0.25),
                noise_sigma=3.0,
                noise_seed=seed * 7919 + 100_000 + j,
            )
        )
    return map_lighting, query_lighting


def build_scene(num_map_frames: int = 30, num_query_frames: int = 20, width: int = 640, height: int = 480, seed: int = 0) -> Scene:
    """The scene in memory: planes with textures, cameras, exact poses and lighting per frame."""
    if num_map_frames < 2 or num_query_frames < 1:
        raise ValueError(f"need at least 2 map frames and 1 query frame, got {num_map_frames} and {num_query_frames}")
    rng = np.random.default_rng(seed)
    sx, sy = width / 640.0, height / 480.0
    map_camera = Camera("PINHOLE", width, height, (MAP_CAMERA[0] * sx, MAP_CAMERA[1] * sy, MAP_CAMERA[2] * sx, MAP_CAMERA[3] * sy))
    query_camera = Camera(
        "PINHOLE", width, height, (QUERY_CAMERA[0] * sx, QUERY_CAMERA[1] * sy, QUERY_CAMERA[2] * sx, QUERY_CAMERA[3] * sy)
    )
    planes = _room_planes(rng)
    map_poses, query_poses = _trajectories(rng, num_map_frames, num_query_frames)
    map_lighting, query_lighting = _lightings(rng, num_map_frames, num_query_frames, seed)
    return _scene(planes, map_camera, query_camera, map_poses, query_poses, map_lighting, query_lighting, seed)


def _scene(planes, map_camera, query_camera, map_poses, query_poses, map_lighting, query_lighting, seed) -> Scene:
    """A :class:`Scene` with its image names (``map_0000.png``, ..., wider past 10,000 frames)."""
    num_map, num_query = len(map_poses), len(query_poses)
    digits = max(4, len(str(max(num_map, num_query) - 1)))
    return Scene(
        planes=planes,
        map_camera=map_camera,
        query_camera=query_camera,
        map_names=[f"map_{k:0{digits}d}.png" for k in range(num_map)],
        map_camera_from_world=map_poses,
        query_names=[f"query_{j:0{digits}d}.png" for j in range(num_query)],
        query_camera_from_world=query_poses,
        map_lighting=map_lighting,
        query_lighting=query_lighting,
        seed=seed,
    )


# --- rendering --------------------------------------------------------------------------------
def _pixel_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates of the pixel centres: x (1xW) and y (Hx1); rays are (x, y, 1)."""
    K = camera.K
    u = np.arange(camera.width) + 0.5  # COLMAP: pixel index i has its centre at i + 0.5
    v = np.arange(camera.height) + 0.5
    # float32 is ample for the depth test and shading (the texture mapping itself is the
    # float64 homography given to warpPerspective) and halves the rendering time.
    x = ((u - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    y = ((v - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
    return x, y


# OpenCV pixel indices are COLMAP coordinates minus 0.5 (both in the image and in the texture).
_INDEX_FROM_PIXEL = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
_PIXEL_FROM_INDEX = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])


def plane_homography(plane: Plane, camera: Camera, camera_from_world: np.ndarray) -> np.ndarray:
    """Image pixel (COLMAP) <- texture pixel (COLMAP) homography induced by the plane."""
    P = camera.K @ camera_from_world[:3, :]
    return P @ np.vstack([plane.texture_to_world(), [0.0, 0.0, 1.0]])


def render_view(
    scene: Scene,
    camera: Camera,
    camera_from_world: np.ndarray,
    lighting: Lighting | None = None,
    rays: tuple[np.ndarray, np.ndarray] | None = None,
):
    """Render one view: (image uint8 HxWx3, depth float32 HxW (inf where nothing), plane index
    int16 HxW (-1 where nothing)). ``lighting=None`` renders the bare textures."""
    rays = _pixel_rays(camera) if rays is None else rays
    height, width = camera.height, camera.width
    R, t = camera_from_world[:3, :3], camera_from_world[:3, 3]
    depth = np.full((height, width), np.inf, np.float32)
    plane_index = np.full((height, width), -1, np.int16)
    x, y = rays
    for index, plane in enumerate(scene.planes):
        # A plane wholly behind the camera covers no pixel (its points' depths are convex
        # combinations of its corners'): skipping it changes no pixel and halves the work in a corridor.
        corners = plane.world_point(
            np.array([0.0, 1.0, 0.0, 1.0]) * plane.texture_size[0], np.array([0.0, 0.0, 1.0, 1.0]) * plane.texture_size[1]
        )
        if np.max(corners @ R[2] + t[2]) < -1e-3:
            continue
        origin = R @ plane.origin + t
        normal = (R @ plane.normal).astype(np.float32)
        u_axis, v_axis = (R @ plane.u_axis).astype(np.float32), (R @ plane.v_axis).astype(np.float32)
        origin = origin.astype(np.float32)
        # Everything below is linear in the ray (x, y, 1), so it is built from a row and a column.
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (normal @ origin) / (normal[0] * x + normal[1] * y + normal[2])  # depth along the optical axis
            a = z * (u_axis[0] * x + u_axis[1] * y + u_axis[2]) - u_axis @ origin
            b = z * (v_axis[0] * x + v_axis[1] * y + v_axis[2]) - v_axis @ origin
        inside = (z > 1e-6) & (a >= 0) & (a <= plane.u_length) & (b >= 0) & (b <= plane.v_length)
        nearer = inside & (z < depth)  # per-pixel depth test: the nearest plane wins
        depth[nearer] = z[nearer]
        plane_index[nearer] = index
    image = np.zeros((height, width, 3), np.uint8)
    for index, plane in enumerate(scene.planes):
        mask = plane_index == index
        if not mask.any():
            continue
        H = plane_homography(plane, camera, camera_from_world)
        texture_index_from_image_index = _INDEX_FROM_PIXEL @ np.linalg.inv(H) @ _PIXEL_FROM_INDEX
        warped = cv2.warpPerspective(
            plane.texture,
            texture_index_from_image_index,
            (width, height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        cv2.copyTo(warped, mask.view(np.uint8), image)
    if lighting is not None:
        image = _apply_lighting(image, depth, rays, camera_from_world, lighting)
    return image, depth, plane_index


def _apply_lighting(image, depth, rays, camera_from_world, lighting: Lighting) -> np.ndarray:
    height, width = depth.shape
    shade = np.ones((height, width), np.float32)
    if lighting.shadows:
        world_from_camera = invert_pose(camera_from_world)
        finite = np.where(np.isfinite(depth), depth, 0.0)
        x, y = rays
        for normal, offset, softness, strength in lighting.shadows:
            # n . X_world = n . (R_wc (z * ray) + C), linear in the ray again.
            n_camera = world_from_camera[:3, :3].T @ np.asarray(normal, float)
            along = finite * (n_camera[0] * x + n_camera[1] * y + n_camera[2])
            signed = (along + np.asarray(normal, float) @ world_from_camera[:3, 3] - offset) / softness
            shade *= (1.0 - strength / (1.0 + np.exp(-np.clip(signed, -50, 50)))).astype(np.float32)
    angle, amplitude = lighting.gradient
    if amplitude:
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        ramp = ((xx / width - 0.5) * np.cos(angle) + (yy / height - 0.5) * np.sin(angle)).astype(np.float32)
        shade *= 1.0 + amplitude * ramp
    value = image.astype(np.float32) / 255.0 * shade[..., None] * np.asarray(lighting.gain, np.float32)
    value = np.clip(value, 0.0, 1.0) ** np.float32(lighting.gamma) * 255.0
    if lighting.noise_sigma:
        rng = np.random.default_rng(lighting.noise_seed)
        value += rng.standard_normal(value.shape, dtype=np.float32) * np.float32(lighting.noise_sigma)
    return np.clip(np.rint(value), 0, 255).astype(np.uint8)


# --- writing the dataset layout ---------------------------------------------------------------
def scene_parameters(num_map_frames, num_query_frames, width, height, seed) -> dict:
    """What scene.json records: enough to tell whether a cached scene is the one asked for."""
    return {
        "generator": "hierloc.synthetic",
        "generator_version": GENERATOR_VERSION,
        "num_map_frames": int(num_map_frames),
        "num_query_frames": int(num_query_frames),
        "width": int(width),
        "height": int(height),
        "seed": int(seed),
    }


def read_scene_parameters(out_dir: str | os.PathLike) -> dict | None:
    """The parameters a generated scene was made with (scene.json), or None if there is none."""
    path = Path(out_dir) / "scene.json"
    try:
        with open(path) as handle:
            return json.load(handle)
    except (OSError, json.JSONDecodeError):
        return None


def generate_scene(
    out_dir: str | os.PathLike, num_map_frames: int = 30, num_query_frames: int = 20, width: int = 640, height: int = 480, seed: int = 0
) -> Path:
    """Render the scene and write it in the shared-dataset layout into ``out_dir`` (replaced
    atomically: written beside it, then renamed). Returns ``out_dir``."""
    scene = build_scene(num_map_frames, num_query_frames, width, height, seed)
    readme = [
        "# hierloc synthetic room (generated, exact ground truth)",
        f"Generated by hierloc.synthetic.generate_scene(seed={seed}): a 10 x 8 x 3 m room of textured",
        "planes (4 walls, floor, ceiling, 3 free-standing panels). Map: a circle of radius 1.2 m at",
        "1.5 m height, daytime light. Queries: another camera, radius 1.55-2.05 m, height 1.15-1.85 m,",
        "warm dim light with gamma 1.25, soft shadows, gradient and noise. Units: metres.",
        f"Map images: {num_map_frames}. Queries: {num_query_frames}. Layout as in ../shared/data/README.md.",
    ]
    return write_dataset(out_dir, scene, readme, scene_parameters(num_map_frames, num_query_frames, width, height, seed))


def write_dataset(out_dir: str | os.PathLike, scene: Scene, readme: list[str], parameters: dict, progress_every: int = 0) -> Path:
    """Render every view of ``scene`` and write the shared-dataset layout into ``out_dir``, with
    README.md from ``readme`` and scene.json from ``parameters``. ``out_dir`` is replaced
    atomically (written beside it, then renamed), so a failed or interrupted run keeps the old one."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    temp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        (temp / "images").mkdir()
        (temp / "map").mkdir()
        png = [cv2.IMWRITE_PNG_COMPRESSION, 1]
        done, total = 0, len(scene.map_names) + len(scene.query_names)
        for camera, names, poses, lightings in (
            (scene.map_camera, scene.map_names, scene.map_camera_from_world, scene.map_lighting),
            (scene.query_camera, scene.query_names, scene.query_camera_from_world, scene.query_lighting),
        ):
            rays = _pixel_rays(camera)
            for name, pose, lighting in zip(names, poses, lightings):
                image, _, _ = render_view(scene, camera, pose, lighting, rays)
                encoded, data = cv2.imencode(".png", image, png)
                if not encoded:
                    raise OSError(f"{temp / 'images' / name}: cannot encode image")
                write_bytes_atomic(temp / "images" / name, data.tobytes())
                done += 1
                if progress_every and done % progress_every == 0:
                    log.info("rendered %d / %d views", done, total)
        map_images = {
            image_id: ColmapImage(image_id, rotmat_to_qvec(pose[:3, :3]), pose[:3, 3], 1, name)
            for image_id, (name, pose) in enumerate(zip(scene.map_names, scene.map_camera_from_world), start=1)
        }
        write_model(ColmapModel({1: scene.map_camera}, map_images, {}), temp / "map")
        write_query_list(temp / "queries_with_intrinsics.txt", [(name, scene.query_camera) for name in scene.query_names])
        write_queries_gt(temp / "queries_gt.txt", dict(zip(scene.query_names, scene.query_camera_from_world)))
        write_text_atomic(temp / "README.md", "\n".join(readme) + "\n")
        write_json_atomic(temp / "scene.json", parameters)
        aside = None
        if out_dir.exists():
            aside = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out_dir, aside)
        os.rename(temp, out_dir)
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    return out_dir


# --- a long robot recording -------------------------------------------------------------------
# A ring corridor: a 16 x 12 x 3 m hall around a 8 x 4 m central block, so that a robot driving
# laps around the block sees different walls all along a ~37 m loop (a map of 1,000 keyframes at
# 7.5 cm is two laps: the scale at which the 10 nearest keyframes are near-duplicates).
HALL_X, HALL_Y = 8.0, 6.0
BLOCK_X, BLOCK_Y = 4.0, 2.0
CORRIDOR_RADIUS = 2.0  # the loop runs mid-corridor: 2 m from the block, 2 m from the hall's walls
MAP_HEIGHT, QUERY_HEIGHT = 0.8, 0.95  # a robot's camera; the second pass is another, taller robot
LONG_SEQUENCE = {"num_keyframes": 1000, "spacing": 0.075, "num_queries": 150, "width": 640, "height": 480, "seed": 0}


def _wall(name: str, left, right, bottom: float, top: float):
    """Layout row of a vertical plane whose texture reads left to right from ``left`` to ``right``
    (xy, as seen by a viewer in front of it)."""
    left, right = np.array(left, float), np.array(right, float)
    u_axis = np.array([*((right - left) / np.linalg.norm(right - left)), 0.0])
    return (name, (left[0], left[1], top), u_axis, np.array([0.0, 0.0, -1.0]), float(np.linalg.norm(right - left)), top - bottom)


def _corridor_planes(rng: np.random.Generator, pixels_per_metre: float) -> list[Plane]:
    X, Y, x, y, Z = HALL_X, HALL_Y, BLOCK_X, BLOCK_Y, ROOM_Z
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    hall = [(-X, Y), (X, Y), (X, -Y), (-X, -Y)]  # clockwise from above: seen from inside
    block = [(-x, -y), (x, -y), (x, y), (-x, y)]  # anticlockwise: seen from outside
    layout = [_wall(f"hall_{i}", hall[i], hall[(i + 1) % 4], 0.0, Z) for i in range(4)]
    layout += [_wall(f"block_{i}", block[i], block[(i + 1) % 4], 0.0, Z) for i in range(4)]
    layout += [("floor", (-X, Y, 0.0), ex, -ey, 2 * X, 2 * Y), ("ceiling", (-X, -Y, Z), ex, ey, 2 * X, 2 * Y)]
    # Free-standing panels 0.6 m off the hall's walls, facing the corridor: occlusions and depth
    # discontinuities, as the demo room's panels. (left xy, right xy, bottom, top)
    panels = [
        ((-3.0, Y - 0.6), (-1.4, Y - 0.6), 0.3, 2.0),
        ((X - 0.6, 2.0), (X - 0.6, 0.6), 0.0, 1.7),
        ((2.5, -Y + 0.6), (1.0, -Y + 0.6), 0.5, 2.4),
    ]
    layout += [_wall(f"panel_{i}", left, right, bottom, top) for i, (left, right, bottom, top) in enumerate(panels)]
    planes = []
    for name, origin, u_axis, v_axis, u_length, v_length in layout:
        texture = make_texture(rng, int(round(u_length * pixels_per_metre)), int(round(v_length * pixels_per_metre)))
        planes.append(Plane(name, np.array(origin, float), np.array(u_axis, float), np.array(v_axis, float), u_length, v_length, texture))
    return planes


def corridor_loop(s) -> tuple[np.ndarray, np.ndarray]:
    """(xy Nx2, heading N in radians) at arc lengths ``s`` along the corridor's centre line: laps
    anticlockwise around the block (on the robot's left), from the middle of its south side."""
    x, y, r = BLOCK_X, BLOCK_Y, CORRIDOR_RADIUS
    arc = np.pi * r / 2
    # Four pieces, one per block corner: a straight from the middle of a side to the corner, a
    # quarter turn left about the corner, a straight to the middle of the next side.
    # (start xy, heading, length to the corner, pivot, length after the corner)
    pieces = [
        ((0.0, -y - r), 0.0, x, (x, -y), y),
        ((x + r, 0.0), np.pi / 2, y, (x, y), x),
        ((0.0, y + r), np.pi, x, (-x, y), y),
        ((-x - r, 0.0), -np.pi / 2, y, (-x, -y), x),
    ]
    s = np.mod(np.atleast_1d(np.asarray(s, float)), corridor_lap_length())
    xy, heading = np.zeros((len(s), 2)), np.zeros(len(s))
    begin = 0.0
    for start, h0, to_corner, pivot, after in pieces:
        direction = np.array([np.cos(h0), np.sin(h0)])
        local = s - begin
        straight = (local >= 0) & (local < to_corner)
        xy[straight] = np.array(start) + np.outer(local[straight], direction)
        heading[straight] = h0
        turning = (local >= to_corner) & (local < to_corner + arc)
        angle = h0 - np.pi / 2 + (local[turning] - to_corner) / r  # the robot's angle about the pivot
        xy[turning] = np.array(pivot) + r * np.column_stack([np.cos(angle), np.sin(angle)])
        heading[turning] = angle + np.pi / 2
        leaving = (local >= to_corner + arc) & (local < to_corner + arc + after)
        left_turned = np.array([-direction[1], direction[0]])
        xy[leaving] = np.array(pivot) + r * direction + np.outer(local[leaving] - to_corner - arc, left_turned)
        heading[leaving] = h0 + np.pi / 2
        begin += to_corner + arc + after
    return xy, heading


def corridor_lap_length() -> float:
    return 2 * np.pi * CORRIDOR_RADIUS + 4 * (BLOCK_X + BLOCK_Y)
    return 2 * np.pi * CORRIDOR_RADIUS + 4 * (BLOCK_X + BLOCK_Y)


#: How far each pass weaves about the centre line (metres, left positive): (offset, amplitude,
#: wavelength). The wavelengths are not divisors of the lap, so each lap of the map runs a little
#: apart from the last; the query pass keeps to the right, nearer the hall's walls.
MAP_WEAVE = (0.0, 0.3, 13.0)
QUERY_WEAVE = (-0.4, 0.2, 9.0)


def _weave(s: np.ndarray, weave, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """(xy, heading) of a path that weaves about the centre line (heading from the dense curve itself)."""
    offset, amplitude, wavelength = weave
    xy, heading = corridor_loop(s)
    lateral = offset + amplitude * np.sin(2 * np.pi * s / wavelength + phase)
    xy = xy + lateral[:, None] * np.column_stack([-np.sin(heading), np.cos(heading)])
    return xy, heading


def robot_pass(num_frames: int, spacing: float, weave, phase: float, first: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(xy Nx2, yaw N) of frames ``spacing`` metres apart *along the driven path* (not the centre
    line, which is shorter at the corners), starting at centre-line arc length ``first``."""
    # Sample the path densely, measure its own arc length, then resample it uniformly.
    step = spacing / 10
    dense_s = first + np.arange(0.0, num_frames * spacing * 1.3 + 1.0, step)
    xy, _ = _weave(dense_s, weave, phase)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    tangent = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    wanted = np.arange(num_frames) * spacing
    frames = np.column_stack([np.interp(wanted, travelled, xy[:, 0]), np.interp(wanted, travelled, xy[:, 1])])
    return frames, np.interp(wanted, travelled, yaw)


def long_sequence_poses(num_keyframes: int, spacing: float, num_queries: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """camera_from_world of the map pass (Nx4x4) and the query pass (Mx4x4), exact as written."""
    rng = np.random.default_rng([seed, 1])  # apart from the textures' stream, so poses do not depend on image size
    xy, yaw = robot_pass(num_keyframes, spacing, MAP_WEAVE, rng.uniform(0, 2 * np.pi))
    # A robot's camera is not perfectly steady: slow sub-degree pitch and roll, millimetre bounce.
    travelled = np.arange(num_keyframes) * spacing
    wobble = [np.sin(2 * np.pi * travelled / period + rng.uniform(0, 2 * np.pi)) for period in (3.1, 4.7, 2.3)]
    pitch = np.radians(2.0 + 0.5 * wobble[0])
    roll = np.radians(0.4 * wobble[1])
    height = MAP_HEIGHT + 0.005 * wobble[2]
    map_poses = [_exact_pose(look_pose((*xy[k], height[k]), yaw[k], pitch[k], roll[k])) for k in range(num_keyframes)]
    # The second pass covers what the map pass drove (one lap at most), at query spacing.
    driven = min(num_keyframes * spacing, corridor_lap_length())
    q_spacing = driven / num_queries
    q_xy, q_yaw = robot_pass(num_queries, q_spacing, QUERY_WEAVE, rng.uniform(0, 2 * np.pi), first=q_spacing / 2)
    query_poses = []
    for j in range(num_queries):
        yaw_j = q_yaw[j] + np.radians(rng.uniform(-5, 5))  # the second robot looks about a little
        pitch_j, roll_j = np.radians(2.0 + rng.uniform(-3, 3)), np.radians(rng.uniform(-2, 2))
        query_poses.append(_exact_pose(look_pose((*q_xy[j], QUERY_HEIGHT + rng.uniform(-0.05, 0.05)), yaw_j, pitch_j, roll_j)))
    return np.array(map_poses), np.array(query_poses)


def build_long_scene(
    num_keyframes: int = 1000, spacing: float = 0.075, num_queries: int = 150, width: int = 640, height: int = 480, seed: int = 0
) -> Scene:
    """The ring corridor with a dense map pass (a robot driving laps, ``spacing`` metres between
    frames) and a sparser second pass for queries (another path, camera, height and lighting)."""
    if num_keyframes < 2 or num_queries < 1 or spacing <= 0:
        raise ValueError(f"need at least 2 keyframes, 1 query and spacing > 0, got {num_keyframes}, {num_queries}, {spacing}")
    rng = np.random.default_rng(seed)
    sx, sy = width / 640.0, height / 480.0
    map_camera = Camera("PINHOLE", width, height, (MAP_CAMERA[0] * sx, MAP_CAMERA[1] * sy, MAP_CAMERA[2] * sx, MAP_CAMERA[3] * sy))
    query_camera = Camera(
        "PINHOLE", width, height, (QUERY_CAMERA[0] * sx, QUERY_CAMERA[1] * sy, QUERY_CAMERA[2] * sx, QUERY_CAMERA[3] * sy)
    )
    # Texture detail scales with the image: a smaller render of the same walls needs no finer
    # texture, and the textures of the whole hall at 150 px/m take ~10 s to draw.
    planes = _corridor_planes(rng, TEXTURE_PIXELS_PER_METRE * width / 640.0)
    map_poses, query_poses = long_sequence_poses(num_keyframes, spacing, num_queries, seed)
    map_lighting, query_lighting = _lightings(rng, num_keyframes, num_queries, seed)
    return _scene(planes, map_camera, query_camera, map_poses, query_poses, map_lighting, query_lighting, seed)


def long_sequence_parameters(num_keyframes, spacing, num_queries, width, height, seed) -> dict:
    """scene.json of a long sequence: what tells a cached one from the one asked for."""
    return {
        "generator": "hierloc.synthetic.long_sequence",
        "generator_version": GENERATOR_VERSION,
        "num_keyframes": int(num_keyframes),
        "spacing_m": float(spacing),
        "num_queries": int(num_queries),
        "width": int(width),
        "height": int(height),
        "seed": int(seed),
    }


def generate_long_sequence(
    out_dir: str | os.PathLike,
    num_keyframes: int = 1000,
    spacing: float = 0.075,
    num_queries: int = 150,
    width: int = 640,
    height: int = 480,
    seed: int = 0,
    progress_every: int = 0,
) -> Path:
    """Render the long sequence into ``out_dir`` in the shared-dataset layout (replaced atomically)."""
    scene = build_long_scene(num_keyframes, spacing, num_queries, width, height, seed)
    laps = num_keyframes * spacing / corridor_lap_length()
    readme = [
        "# hierloc synthetic long sequence (generated, exact ground truth)",
        f"Generated by hierloc.synthetic.generate_long_sequence(seed={seed}): a ring corridor, a 16 x 12 x 3 m hall",
        "around an 8 x 4 m block, of textured planes (8 walls, floor, ceiling, 3 free-standing panels).",
        f"Map: a robot's camera at {MAP_HEIGHT} m driving {laps:.2f} laps ({corridor_lap_length():.1f} m each) around the block,",
        f"{num_keyframes} frames {spacing} m apart, looking forward, weaving +-{MAP_WEAVE[1]} m about the corridor's centre line,",
        "daytime light. Queries: a second pass, another camera at 0.9-1.0 m, 0.2-0.6 m to the right, +-5 deg yaw,",
        "warm dim light with gamma 1.25, soft shadows, gradient and noise. Units: metres.",
        f"Map images: {num_keyframes}. Queries: {num_queries}. {width}x{height}. Layout as in ../shared/data/README.md.",
    ]
    parameters = long_sequence_parameters(num_keyframes, spacing, num_queries, width, height, seed)
    return write_dataset(out_dir, scene, readme, parameters, progress_every)


def ensure_long_sequence(out_dir: str | os.PathLike, rebuild: bool = False, **parameters) -> tuple[Path, float, bool]:
    """The long sequence in ``out_dir``, generated unless the one there was made with the same
    parameters (LONG_SEQUENCE's, updated by ``parameters``) -> (path, seconds spent, generated now)."""
    wanted = {**LONG_SEQUENCE, **parameters}
    out_dir = Path(out_dir)
    if not rebuild and read_scene_parameters(out_dir) == long_sequence_parameters(**wanted):
        return out_dir, 0.0, False
    log.info("generating the synthetic long sequence into %s (%s) ...", out_dir, wanted)
    started = time.perf_counter()
    generate_long_sequence(out_dir, **wanted, progress_every=100)
    return out_dir, time.perf_counter() - started, True


# --- large synthetic maps ---------------------------------------------------------------------
def synthetic_trajectory(num_keyframes: int, spacing: float = 1.0, seed: int = 0) -> np.ndarray:
    """world_from_camera Kx4x4 of a forward-looking camera driving a smooth winding path."""
    rng = np.random.default_rng(seed)
    turn = rng.standard_normal(num_keyframes) * 0.02
    window = min(15, num_keyframes)  # np.convolve's "same" is only that when the window is shorter
    turn = np.convolve(turn, np.ones(window) / window, mode="same")  # gentle curves, no jerks
    heading = np.cumsum(turn)
    steps = spacing * np.column_stack([np.cos(heading), np.sin(heading), np.zeros(num_keyframes)])
    positions = np.cumsum(steps, axis=0) - steps[0] + np.array([0.0, 0.0, 1.5])
    forward = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(num_keyframes)])
    right = np.column_stack([np.sin(heading), -np.cos(heading), np.zeros(num_keyframes)])
    down = np.tile([0.0, 0.0, -1.0], (num_keyframes, 1))
    poses = np.zeros((num_keyframes, 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = right, down, forward
    poses[:, :3, 3] = positions
    poses[:, 3, 3] = 1.0
    return poses


def random_sift_descriptors(rng: np.random.Generator, count: int, chunk: int = 65536) -> np.ndarray:
    """uint8 Nx128 descriptors shaped like SIFT's: non-negative, sparse-ish, L2 norm ~512."""
    out = np.empty((count, 128), np.uint8)
    for start in range(0, count, chunk):
        d = rng.standard_exponential((min(chunk, count - start), 128), dtype=np.float32) ** 2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d = np.minimum(d, 0.2)  # SIFT's clamp before renormalising
        d *= 512.0 / np.linalg.norm(d, axis=1, keepdims=True)
        out[start : start + len(d)] = np.minimum(np.rint(d), 255)
    return out


def synthetic_map(
    num_keyframes: int,
    num_points: int,
    observations_per_point: float = 4.0,
    seed: int = 0,
    camera: Camera | None = None,
    pixel_noise: float = 0.5,
):
    """A random map of any size with realistic covisibility, built without rendering.

    Keyframes follow :func:`synthetic_trajectory` (1 m apart, looking ahead). Each point is placed
    in front of its last observer (random pixel, depth 2-30 m) and seen by a run of consecutive
    keyframes before it (mean length ``observations_per_point``, at least 2); observations are
    the true projections plus Gaussian noise, and only those inside the image are kept.
    The paper's size (1,400 keyframes, 455k points) takes a few seconds."""
    from .map import Map

    if num_keyframes < 2:
        raise ValueError(f"synthetic_map needs at least 2 keyframes, got {num_keyframes}")
    if num_points < 0 or observations_per_point < 2:
        raise ValueError(f"need num_points >= 0 and observations_per_point >= 2, got {num_points}, {observations_per_point}")
    camera = camera or Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    rng = np.random.default_rng(seed)
    world_from_camera = synthetic_trajectory(num_keyframes, seed=seed)
    camera_from_world = np.array([invert_pose(T) for T in world_from_camera])
    K = camera.K
    max_track = int(min(num_keyframes, max(2, round(3 * observations_per_point))))

    xyz_parts, obs_parts, total = [], [], 0
    while total < num_points:
        batch = int((num_points - total) * 1.15) + 16
        track = np.clip(2 + rng.poisson(observations_per_point - 2, batch), 2, max_track)
        last = rng.integers(track - 1, num_keyframes)  # last observer; the run ends there
        pixels = rng.uniform([20, 20], [camera.width - 20, camera.height - 20], size=(batch, 2))
        depth = rng.uniform(2.0, 30.0, batch)
        rays = np.column_stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(batch)])
        points_camera = rays * depth[:, None]
        wfc = world_from_camera[last]
        xyz = np.einsum("nij,nj->ni", wfc[:, :3, :3], points_camera) + wfc[:, :3, 3]
        obs_point, obs_keyframe, obs_xy = [], [], []
        for step in range(max_track):
            has = np.flatnonzero(track > step)
            keyframe = last[has] - step
            cfw = camera_from_world[keyframe]
            pc = np.einsum("nij,nj->ni", cfw[:, :3, :3], xyz[has]) + cfw[:, :3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            uv += rng.standard_normal(uv.shape) * pixel_noise
            ok = (pc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
            obs_point.append(has[ok])
            obs_keyframe.append(keyframe[ok])
            obs_xy.append(uv[ok])
        obs_point = np.concatenate(obs_point)
        obs_keyframe = np.concatenate(obs_keyframe)
        obs_xy = np.concatenate(obs_xy)
        seen = np.bincount(obs_point, minlength=batch)
        keep = np.flatnonzero(seen >= 2)[: num_points - total]
        new_index = np.full(batch, -1, np.int64)
        new_index[keep] = np.arange(len(keep)) + total
        kept_obs = new_index[obs_point] >= 0
        xyz_parts.append(xyz[keep])
        obs_parts.append((obs_keyframe[kept_obs], new_index[obs_point[kept_obs]], obs_xy[kept_obs]))
        total += len(keep)

    points_xyz = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))
    obs_keyframe = np.concatenate([p[0] for p in obs_parts]) if obs_parts else np.zeros(0, np.int64)
    obs_point = np.concatenate([p[1] for p in obs_parts]) if obs_parts else np.zeros(0, np.int64)
    obs_xy = np.concatenate([p[2] for p in obs_parts]) if obs_parts else np.zeros((0, 2))
    return Map.from_observations(
        keyframe_names=[f"kf_{k:05d}.png" for k in range(num_keyframes)],
        cameras=[camera],
        keyframe_camera=np.zeros(num_keyframes, np.int32),
        keyframe_world_from_camera=world_from_camera,
        points_xyz=points_xyz,
        points_descriptor=random_sift_descriptors(rng, len(points_xyz)),
        obs_keyframe=obs_keyframe,
        obs_point=obs_point,
        obs_xy=obs_xy,
        # random SIFT-like descriptors of no particular kind: recorded as the default profile's
        metadata={"source": "hierloc.synthetic.synthetic_map", "seed": int(seed), "local_descriptor": {"kind": "rootsift"}},
    )
