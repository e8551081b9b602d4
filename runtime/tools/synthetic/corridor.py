"""The long robot recording: a ring corridor around a central block, a dense map pass over two laps
and a query pass on another path (:func:`generate_long_sequence`, :func:`ensure_long_sequence`)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ...geometry import Camera
from ...log import get_logger
from .dataset import read_scene_parameters, write_dataset
from .scene import (
    GENERATOR_VERSION,
    MAP_CAMERA,
    QUERY_CAMERA,
    ROOM_Z,
    TEXTURE_PIXELS_PER_METRE,
    Plane,
    Scene,
    _exact_pose,
    _lightings,
    _scene,
    look_pose,
    make_texture,
)

log = get_logger("synthetic")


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
        "generator": "hierloc.tools.synthetic.long_sequence",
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
        f"Generated by hierloc.tools.synthetic.generate_long_sequence(seed={seed}): a ring corridor, a 16 x 12 x 3 m hall",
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
