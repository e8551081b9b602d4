"""A keyframe to build a map from: one image with its camera and its known pose.

Every builder takes these (:func:`hierloc.build.builder.build_map`, the COLMAP, kapture, bag and
trajectory inputs), so a keyframe is read by name (``kf.path``, ``kf.world_from_camera``), never
unpacked by position."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..geometry import Camera, invert_pose


@dataclass(frozen=True, eq=False)
class Keyframe:
    """``name`` (the map's keyframe name, unique in a build), ``path`` (its image file), ``camera``
    (of that image, at its full size), ``world_from_camera`` (4x4, float64, read-only) and ``stamp``
    (seconds on the recording's clock; None for a dataset's images)."""

    name: str
    path: Path
    camera: Camera
    world_from_camera: np.ndarray = field(repr=False)
    stamp: float | None = None

    def __post_init__(self):
        pose = np.array(self.world_from_camera, dtype=np.float64)  # a copy: the keyframe owns its pose
        if pose.shape != (4, 4):
            raise ValueError(f"keyframe {self.name}: world_from_camera must be 4x4, got shape {pose.shape}")
        pose.setflags(write=False)
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "world_from_camera", pose)
        if self.stamp is not None:
            object.__setattr__(self, "stamp", float(self.stamp))

    @property
    def camera_from_world(self) -> np.ndarray:
        return invert_pose(self.world_from_camera)

    def moved(self, world_from_camera: np.ndarray) -> "Keyframe":
        """The same image at another pose (a map carried into another frame)."""
        return replace(self, world_from_camera=world_from_camera)


def keyframe_list(keyframes, who: str) -> list[Keyframe]:
    """``keyframes`` as a list, each checked to be a :class:`Keyframe` (a positional tuple is refused)."""
    keyframes = list(keyframes)
    for item in keyframes:
        if not isinstance(item, Keyframe):
            raise TypeError(f"{who}: expected hierloc.map.Keyframe items, got {type(item).__name__}")
    return keyframes
