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

import cv2  # noqa: F401 (tests patch OpenCV's writer through this module)

from .corridor import (
    BLOCK_X,
    BLOCK_Y,
    CORRIDOR_RADIUS,
    HALL_X,
    HALL_Y,
    LONG_SEQUENCE,
    MAP_HEIGHT,
    MAP_WEAVE,
    QUERY_HEIGHT,
    QUERY_WEAVE,
    build_long_scene,
    corridor_lap_length,
    corridor_loop,
    ensure_long_sequence,
    generate_long_sequence,
    long_sequence_parameters,
    long_sequence_poses,
    robot_pass,
)
from .dataset import generate_scene, read_scene_parameters, scene_parameters, write_dataset
from .maps import random_sift_descriptors, synthetic_map, synthetic_trajectory
from .render import plane_homography, render_view
from .scene import (
    GENERATOR_VERSION,
    MAP_CAMERA,
    QUERY_CAMERA,
    ROOM_X,
    ROOM_Y,
    ROOM_Z,
    TEXTURE_PIXELS_PER_METRE,
    Lighting,
    Plane,
    Scene,
    build_scene,
    look_pose,
    make_texture,
)

__all__ = [
    "BLOCK_X",
    "BLOCK_Y",
    "CORRIDOR_RADIUS",
    "GENERATOR_VERSION",
    "HALL_X",
    "HALL_Y",
    "LONG_SEQUENCE",
    "Lighting",
    "MAP_CAMERA",
    "MAP_HEIGHT",
    "MAP_WEAVE",
    "Plane",
    "QUERY_CAMERA",
    "QUERY_HEIGHT",
    "QUERY_WEAVE",
    "ROOM_X",
    "ROOM_Y",
    "ROOM_Z",
    "Scene",
    "TEXTURE_PIXELS_PER_METRE",
    "build_long_scene",
    "build_scene",
    "corridor_lap_length",
    "corridor_loop",
    "ensure_long_sequence",
    "generate_long_sequence",
    "generate_scene",
    "long_sequence_parameters",
    "long_sequence_poses",
    "look_pose",
    "make_texture",
    "plane_homography",
    "random_sift_descriptors",
    "read_scene_parameters",
    "render_view",
    "robot_pass",
    "scene_parameters",
    "synthetic_map",
    "synthetic_trajectory",
    "write_dataset",
]
