"""Keyframes chosen from a stream (issue 20): a 30 Hz recording must not become 30 keyframes a second.

A frame with a pose becomes a keyframe when it is the first, when its camera moved at least
``build.keyframe_min_translation`` (map units) or turned at least ``build.keyframe_min_rotation_deg``
from the last keyframe, or when the last keyframe is older than ``build.keyframe_max_gap_s`` (0: no
time rule). The others are not taken, and so are frames without a pose or a readable image; every
frame's decision is kept (:meth:`KeyframeSelector.record`, stored in the map's manifest under
``metadata.keyframe_selection``), so a map says which frames it took and why it left the others.

A threshold of 0 turns its rule off; both 0 take every frame (``every``). Decisions: ``first``,
``translation``, ``rotation``, ``gap``, ``every`` (taken); ``near`` (moved and turned less
than the thresholds), ``no pose``, ``bad image`` (not taken; the frame's own reason in ``details``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..config import BuildConfig
from ..geometry import rotation_angle_deg

TAKEN = ("first", "translation", "rotation", "gap", "every")


@dataclass
class Decision:
    index: int
    name: str
    stamp: float
    decision: str
    detail: str = ""

    @property
    def taken(self) -> bool:
        return self.decision in TAKEN


class KeyframeSelector:
    """One pass over the frames, in stream order: ``consider`` a frame with its pose, or ``skip`` one
    that has none (``no pose``, ``bad image``)."""

    def __init__(self, min_translation: float = 0.1, min_rotation_deg: float = 5.0, max_gap_s: float = 0.0):
        if min_translation < 0 or min_rotation_deg < 0 or max_gap_s < 0:
            raise ValueError("keyframe thresholds must be >= 0")
        self.min_translation = float(min_translation)
        self.min_rotation_deg = float(min_rotation_deg)
        self.max_gap_s = float(max_gap_s)
        self.decisions: list[Decision] = []
        self._last: tuple[float, np.ndarray] | None = None
        self._before: tuple[float, np.ndarray] | None = None

    @classmethod
    def from_config(cls, config: BuildConfig) -> "KeyframeSelector":
        return cls(config.keyframe_min_translation, config.keyframe_min_rotation_deg, config.keyframe_max_gap_s)

    def consider(self, index: int, name: str, stamp: float, world_from_camera: np.ndarray) -> bool:
        """Whether the frame becomes a keyframe (and it is then the one the next frames are measured from)."""
        T = np.asarray(world_from_camera, dtype=np.float64)
        if self._last is None:
            decision, detail = "first", ""
        else:
            last_stamp, last = self._last
            moved = float(np.linalg.norm(T[:3, 3] - last[:3, 3]))
            turned = rotation_angle_deg(last[:3, :3], T[:3, :3])
            detail = f"{moved:.3g} units, {turned:.3g} deg from the last keyframe"
            if self.min_translation > 0 and moved >= self.min_translation:
                decision = "translation"
            elif self.min_rotation_deg > 0 and turned >= self.min_rotation_deg:
                decision = "rotation"
            elif self.max_gap_s > 0 and stamp - last_stamp >= self.max_gap_s:
                decision, detail = "gap", f"{stamp - last_stamp:.3g} s after the last keyframe"
            elif self.min_translation == 0 and self.min_rotation_deg == 0:
                decision = "every"  # both thresholds 0: every frame (a folder that holds keyframes already)
            else:
                decision = "near"
        self.decisions.append(Decision(index, name, float(stamp), decision, detail))
        if decision in TAKEN:
            self._before, self._last = self._last, (float(stamp), T)
            return True
        return False

    def untake(self, decision: str, detail: str) -> None:
        """The frame just taken cannot be used after all (its image is bad): the keyframe before it
        stands, and the frame is recorded with ``decision``."""
        self.decisions[-1].decision, self.decisions[-1].detail = decision, detail
        self._last = self._before

    def skip(self, index: int, name: str, stamp: float, decision: str, detail: str) -> None:
        self.decisions.append(Decision(index, name, float(stamp), decision, detail))

    def taken(self) -> list[Decision]:
        return [d for d in self.decisions if d.taken]

    def counts(self) -> dict[str, int]:
        return dict(Counter(d.decision for d in self.decisions))

    def record(self) -> dict:
        """What the map's manifest keeps (``metadata.keyframe_selection``): the rule, the counts and
        every frame's decision, as parallel lists (compact for 10,000 frames)."""
        return {
            "rule": {
                "keyframe_min_translation": self.min_translation,
                "keyframe_min_rotation_deg": self.min_rotation_deg,
                "keyframe_max_gap_s": self.max_gap_s,
            },
            "frames": len(self.decisions),
            "keyframes": sum(d.taken for d in self.decisions),
            "counts": self.counts(),
            "index": [d.index for d in self.decisions],
            "name": [d.name for d in self.decisions],
            "stamp": [round(d.stamp, 9) for d in self.decisions],
            "decision": [d.decision for d in self.decisions],
            "detail": [d.detail for d in self.decisions],
        }
