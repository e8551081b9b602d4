"""The synthetic room: its planes, textures, lighting, camera trajectories, and the :class:`Scene`
that holds them (:func:`build_scene`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ...formats.queries import format_pose
from ...geometry import Camera, invert_pose, pose_from_qt, pose_matrix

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
