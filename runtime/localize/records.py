"""The pose record of a frame, as every program writes it: schema 1 (:mod:`hierloc.formats.poses`)
from a localizer's :class:`~hierloc.localize.localizer.Result`, with its covariance. ``hierloc serve``
publishes it; ``hierloc replay`` and ``hierloc evaluate`` write the same record and add the truth
(:func:`with_truth`), so one reader serves all three ``poses.jsonl`` files."""

from __future__ import annotations

import time

import numpy as np

from ..formats.poses import make_record
from ..geometry import pose_error, undistort_points
from ..log import get_logger
from .covariance import pose_covariance

log = get_logger("records")


def setting_of(localizer, result=None) -> tuple[dict, dict]:
    """The knobs a frame ran with: the localizer's own record of them (``Result.setting``: N, ε,
    resolution, keypoints, places, RANSAC cap, overlap), or, for a frame that never reached it,
    the profile's; and, apart, what does not change per frame (profile, prior, budget)."""
    profile = localizer.profile
    governor = getattr(localizer, "governor", None)
    result = result or {}
    knobs = result.get("setting")
    if not isinstance(knobs, dict) or not knobs:
        knobs = {
            "num_prior_frames": int(getattr(localizer, "num_prior_frames", profile.retrieval.num_prior_frames)),
            "epsilon": float(getattr(localizer, "epsilon", profile.matching.epsilon)),
            "resize_max": int(profile.features.resize_max),
            "max_keypoints": int(profile.features.max_keypoints),
        }
    budget = getattr(governor, "budget_ms", None) if governor is not None else None
    context = {"profile": profile.name, "prior": profile.localizer.prior, "budget_ms": None if budget is None else float(budget)}
    return dict(knobs), context


def covariance_of(result) -> np.ndarray | None:
    points_2d = getattr(result, "inlier_points_2d", None)
    camera = getattr(result, "working_camera", None)
    if not result.success or points_2d is None or camera is None:
        return None
    K = camera.K
    return pose_covariance(result.world_from_camera, K, undistort_points(points_2d, K, camera.distortion), result.inlier_points_3d)


def frame_record(
    localizer, frame_index: int, name: str, capture_time: float, result=None, reason: str = "", dropped: int = 0, stamp=None
) -> dict:
    """The schema-1 record of one frame, as serve, replay, bag replay and evaluate write it:
    ``result`` (a Result, or None for a frame that never reached the localizer, with ``reason``),
    its knobs, context and covariance; ``stamp``: a recording's header stamp (seconds), if any."""
    covariance = None
    if result is not None:
        try:
            covariance = covariance_of(result)
        except (ValueError, np.linalg.LinAlgError) as error:  # the pose stands; its covariance is unknown
            log.warning(f"frame {frame_index}: no covariance ({error})")
    data = result.to_dict() if result is not None else None
    setting, context = setting_of(localizer, data)
    record = make_record(frame_index, name, capture_time, time.time(), dropped, data, setting, covariance, reason, context=context)
    if stamp is not None:
        record["stamp"] = float(stamp)
    return record


def with_truth(record: dict, truth: np.ndarray | None) -> dict:
    """Replay's and evaluate's keys, for a run with ground truth: ``truth`` (world_from_camera, 4x4;
    null for a query the ground truth lacks), ``position_error_m`` and ``rotation_error_deg`` (null
    when not localized or without its truth)."""
    record["truth"] = None if truth is None else np.asarray(truth).tolist()
    record["position_error_m"] = record["rotation_error_deg"] = None
    if truth is not None and record["success"]:
        record["position_error_m"], record["rotation_error_deg"] = pose_error(np.asarray(record["world_from_camera"]), truth)
    return record
