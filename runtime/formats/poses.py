"""The pose record ``hierloc serve`` publishes, schema 1 (one JSON object per frame).

Every output (``jsonl:``, ``unix:``, ``udp:``, ``stdout``) carries the same object, one per line
or one per datagram; the README's "Pose records" section documents each field. A consumer checks
``schema`` and ignores keys it does not know (later versions only add keys).
"""

from __future__ import annotations

import json

import numpy as np

from ..geometry import rotmat_to_qvec

SCHEMA = 1

#: The keys every schema-1 record has (a failed frame has them too, with nulls for the pose).
KEYS = (
    "schema",
    "frame",
    "name",
    "capture_time",
    "publish_time",
    "dropped",
    "success",
    "reason",
    "world_from_camera",
    "quaternion_wxyz",
    "translation",
    "covariance",
    "inliers",
    "setting",
    "profile",
    "prior",
    "budget_ms",
    "timings_ms",
    "prior_used",
    "tracking_state",
    "consistent",
    "predicted_from",
)


def make_record(
    frame_index: int,
    name: str,
    capture_time: float,
    publish_time: float,
    dropped: int,
    result: dict | None,
    setting: dict,
    covariance: np.ndarray | None = None,
    reason: str = "",
    context: dict | None = None,
) -> dict:
    """A schema-1 record from ``Result.to_dict()`` (or None for a frame that never reached the
    localizer, with ``reason``). ``setting``: the frame's knobs (``Result.setting``); ``context``:
    ``profile``, ``prior``, ``budget_ms``. Poses keep full float precision; covariances 6 digits."""
    context = context or {}
    result = result or {}
    success = bool(result.get("success", False))
    world_from_camera = result.get("world_from_camera") if success else None
    record = {
        "schema": SCHEMA,
        "frame": int(frame_index),
        "name": name,
        "capture_time": round(float(capture_time), 6),
        "publish_time": round(float(publish_time), 6),
        "dropped": int(dropped),
        "success": success,
        "reason": "" if success else (reason or result.get("reason") or "no valid pose"),
        "world_from_camera": world_from_camera,
        "quaternion_wxyz": None,
        "translation": None,
        "covariance": None,
        "inliers": int(result.get("num_inliers", 0)) if success else 0,
        "setting": setting,
        "profile": context.get("profile"),
        "prior": context.get("prior"),
        "budget_ms": context.get("budget_ms"),
        "timings_ms": result.get("timings_ms", {}),
        # A stream's state (hierloc.stream.tracking); a single frame: the profile's prior, not judged.
        "prior_used": result.get("prior_used") or context.get("prior"),
        "tracking_state": result.get("tracking_state"),
        "consistent": result.get("consistent"),
        "predicted_from": result.get("predicted_from") or "none",
    }
    if world_from_camera is not None:
        T = np.asarray(world_from_camera, dtype=np.float64)
        record["quaternion_wxyz"] = rotmat_to_qvec(T[:3, :3]).tolist()
        record["translation"] = T[:3, 3].tolist()
        if covariance is not None:
            record["covariance"] = [[float(f"{v:.6g}") for v in row] for row in np.asarray(covariance)]
    # The localizer's other fields (matches, places, prior frames) follow, for diagnosis.
    for key in ("num_matches", "num_keypoints", "places_found", "places_tried", "place", "prior_frames", "path", "place_points"):
        if key in result:
            record[key] = result[key]
    return record


def encode(record: dict) -> bytes:
    """One line of UTF-8 JSON (no NaN: a value that is not finite is a bug, not data)."""
    return (json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n").encode()
