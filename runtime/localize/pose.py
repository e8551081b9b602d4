"""Absolute pose from 2D-3D matches: PnP in RANSAC, refinement on the inliers, validity checks.

Solvers (``pose.solver``): ``p3p`` (OpenCV P3P RANSAC to the iteration cap, the paper's),
``magsac`` (solvePnPRansac's USAC_MAGSAC preset) and ``usac``: ``cv2.UsacParams`` with the
PROSAC sampler over the matches sorted best ratio-test quality first, MSAC score, an LSQ
polish and an LM refinement on the inliers, run in rounds of ``round_iterations`` with a new seed each. Between
rounds the clock is read (the caller may inject one) and the search stops when

* the RANSAC termination bound is met: the iterations run so far would have found, with
  ``confidence``, a pose with the best inlier count seen, or with ``need`` inliers if that is more
  (``need``: the inliers any pose must have to be accepted, so a hopeless place stops as soon as
  enough iterations show no acceptable pose exists), or
* ``iterations`` (the cap over all rounds) are spent, or the time cap or deadline has passed.

Pixels are hierloc (COLMAP) pixels and ``K`` is :attr:`Camera.K` of the same (working) image:
the two follow one convention, so OpenCV gets them as they are, with no 0.5 offset.
``solvePnPRansac`` returns ``camera_from_world``; it is inverted to ``world_from_camera`` here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import invert_pose, pose_matrix

SOLVERS = {"p3p": cv2.SOLVEPNP_P3P, "magsac": cv2.USAC_MAGSAC}
SAMPLE_SIZE = 3  # P3P's minimal sample (USAC's PnP solver too)


@dataclass
class PoseEstimate:
    success: bool
    camera_from_world: np.ndarray | None
    world_from_camera: np.ndarray | None
    num_inliers: int
    inliers: np.ndarray  # indices into the matches given
    reason: str = ""
    iterations: int = 0  # RANSAC iterations granted (usac: rounds x round size; others: the cap)
    rounds: int = 0


def _failure(reason: str, num_inliers: int = 0, iterations: int = 0, rounds: int = 0) -> PoseEstimate:
    return PoseEstimate(False, None, None, num_inliers, np.zeros(0, dtype=np.int32), reason, iterations, rounds)


def required_iterations(inlier_ratio: float, confidence: float, sample_size: int = SAMPLE_SIZE) -> float:
    """RANSAC's bound: iterations after which an all-inlier sample was drawn with ``confidence``."""
    w = min(max(float(inlier_ratio), 0.0), 1.0)
    if w >= 1.0:
        return 1.0
    p = w**sample_size
    if p <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log1p(-p)


def usac_params(config, seed: int, max_iterations: int):
    params = cv2.UsacParams()
    params.threshold = float(config.reprojection_error_px)
    params.confidence = float(config.confidence)
    params.maxIterations = int(max_iterations)
    params.sampler = cv2.SAMPLING_PROSAC
    params.score = cv2.SCORE_METHOD_MSAC
    # No inner LO: with it (10 x 12-point non-minimal fits) a round cost 8.9 ms on 300 matches at
    # 80 % outliers, without it 1.3 ms, same 62 inliers (this machine); the LSQ polish and the LM
    # refinement on the inliers (_finish) are the local optimisation that stays.
    params.loMethod = cv2.LOCAL_OPTIM_NULL
    params.final_polisher = cv2.LSQ_POLISHER
    params.final_polisher_iterations = 5
    params.randomGeneratorState = int(seed)
    params.isParallel = False
    return params


def _usac_rounds(points_3d, points_2d, K, distortion, config, need: int, deadline, clock):
    """USAC in rounds: (rvec, tvec, inliers or None, iterations granted, rounds)."""
    num = len(points_2d)
    best = (None, None, None)
    best_count = 0
    spent = 0
    rounds = 0
    cap = int(config.iterations)
    started = clock()
    time_cap = started + config.max_time_ms / 1000.0 if config.max_time_ms > 0 else math.inf
    stop_at = min(time_cap, math.inf if deadline is None else float(deadline))
    while spent < cap:
        size = min(int(config.round_iterations), cap - spent)
        try:
            ok, _, rvec, tvec, inliers = cv2.solvePnPRansac(
                points_3d, points_2d, K, distortion, params=usac_params(config, rounds + 1, size)
            )
        except cv2.error:  # a degenerate round (e.g. collinear samples): the next seed may do
            ok, inliers = False, None
        spent += size
        rounds += 1
        count = 0 if inliers is None or not ok else len(inliers)
        if count > best_count:
            best, best_count = (rvec, tvec, inliers), count
        if spent >= required_iterations(max(best_count, need) / num, config.confidence):
            break
        if clock() >= stop_at:
            break
    return best[0], best[1], best[2], spent, rounds


def estimate_pose(
    points_2d: np.ndarray,
    points_3d: np.ndarray,
    camera,
    config,
    quality=None,
    need: int = 0,
    deadline: float | None = None,
    clock=time.perf_counter,
) -> PoseEstimate:
    """PnP-RANSAC with ``config.solver``; valid with >= ``min_inliers`` inliers in front of it.

    ``quality``: per match, smaller is better (the ratio-test d1/d2): ``usac`` samples the
    matches in that order (PROSAC). ``need``: the inliers the caller will accept (at least
    ``min_inliers``), for the hopeless-place exit. ``deadline``: a ``clock()`` value after
    which no further round starts (``usac``)."""
    points_2d = np.ascontiguousarray(points_2d, dtype=np.float64).reshape(-1, 2)
    points_3d = np.ascontiguousarray(points_3d, dtype=np.float64).reshape(-1, 3)
    if len(points_2d) != len(points_3d):
        raise ValueError(f"{len(points_2d)} 2D points but {len(points_3d)} 3D points")
    num = len(points_2d)
    if num < max(config.min_inliers, 4):
        return _failure(f"too few matches ({num} < {max(config.min_inliers, 4)})")
    K = camera.K
    distortion = camera.distortion
    iterations = int(config.iterations)
    rounds = 1
    if config.solver == "usac":
        order = None
        if quality is not None:
            order = np.argsort(np.asarray(quality).reshape(-1)[:num], kind="stable")
            points_2d, points_3d = points_2d[order], points_3d[order]
        need = max(int(need), int(config.min_inliers))
        rvec, tvec, inliers, iterations, rounds = _usac_rounds(points_3d, points_2d, K, distortion, config, need, deadline, clock)
        if inliers is None or len(inliers) < config.min_inliers:
            count = 0 if inliers is None else len(inliers)
            return _failure(f"RANSAC found {count} inliers (< {config.min_inliers})", count, iterations, rounds)
        estimate = _finish(points_2d, points_3d, K, distortion, config, rvec, tvec, inliers)
        estimate.iterations, estimate.rounds = iterations, rounds
        if order is not None and estimate.success:
            estimate.inliers = np.sort(order[estimate.inliers]).astype(np.int32)
        return estimate
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points_3d,
            points_2d,
            K,
            distortion,
            iterationsCount=int(config.iterations),
            reprojectionError=float(config.reprojection_error_px),
            confidence=float(config.confidence),
            flags=SOLVERS[config.solver],
        )
    except cv2.error as error:  # degenerate samples (e.g. all points collinear)
        return _failure(f"solvePnPRansac failed: {str(error).strip().splitlines()[-1]}")
    if not ok or inliers is None or len(inliers) < config.min_inliers:
        return _failure(
            f"RANSAC found {0 if inliers is None else len(inliers)} inliers (< {config.min_inliers})",
            0 if inliers is None else len(inliers),
            iterations,
            rounds,
        )
    estimate = _finish(points_2d, points_3d, K, distortion, config, rvec, tvec, inliers)
    estimate.iterations, estimate.rounds = iterations, rounds
    return estimate


def refine_pose(points_2d: np.ndarray, points_3d: np.ndarray, camera, config, camera_from_world: np.ndarray) -> PoseEstimate:
    """No RANSAC: the matches within ``config.reprojection_error_px`` of their pixels under a known
    pose (``camera_from_world``, e.g. the first guided pass's) are its inliers, refined and recounted
    as a RANSAC pose's are (:func:`_finish`). A failure with fewer than ``config.min_inliers``."""
    points_2d = np.ascontiguousarray(points_2d, dtype=np.float64).reshape(-1, 2)
    points_3d = np.ascontiguousarray(points_3d, dtype=np.float64).reshape(-1, 3)
    if len(points_2d) < max(config.min_inliers, 4):
        return _failure(f"too few matches ({len(points_2d)} < {max(config.min_inliers, 4)})")
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(camera_from_world[:3, :3], dtype=np.float64))
    tvec = np.ascontiguousarray(camera_from_world[:3, 3], dtype=np.float64).reshape(3, 1)
    projected, _ = cv2.projectPoints(points_3d, rvec, tvec, camera.K, camera.distortion)
    errors = np.linalg.norm(projected.reshape(-1, 2) - points_2d, axis=1)
    inliers = np.flatnonzero(errors < config.reprojection_error_px).astype(np.int32)
    if len(inliers) < config.min_inliers:
        return _failure(
            f"{len(inliers)} matches within {config.reprojection_error_px} px of the seed pose (< {config.min_inliers})", len(inliers)
        )
    estimate = _finish(points_2d, points_3d, camera.K, camera.distortion, config, rvec, tvec, inliers)
    estimate.iterations, estimate.rounds = 0, 0
    return estimate


def _finish(points_2d, points_3d, K, distortion, config, rvec, tvec, inliers) -> PoseEstimate:
    """Refinement on the inliers, recount, cheirality and finiteness checks."""
    inliers = inliers.reshape(-1).astype(np.int32)
    if config.refine:
        rvec, tvec = cv2.solvePnPRefineLM(points_3d[inliers], points_2d[inliers], K, distortion, rvec, tvec)
        # Refinement can move the pose: recount inliers with the refined one.
        projected, _ = cv2.projectPoints(points_3d, rvec, tvec, K, distortion)
        errors = np.linalg.norm(projected.reshape(-1, 2) - points_2d, axis=1)
        refined = np.flatnonzero(errors < config.reprojection_error_px).astype(np.int32)
        if len(refined) >= len(inliers) * 0.9:
            inliers = refined
        # Annealed refinement: least squares over inliers up to 12 px lets the worst of them pull
        # the pose (pycolmap refines with a Cauchy loss instead); refitting on the inliers within
        # T/2, T/4, ... down to refine_anneal_px approximates that robust fit.
        threshold = config.reprojection_error_px / 2.0
        while config.refine_anneal_px > 0 and threshold >= config.refine_anneal_px:
            tight = np.flatnonzero(errors < threshold)
            if len(tight) < max(config.min_inliers, 6):
                break
            rvec, tvec = cv2.solvePnPRefineLM(points_3d[tight], points_2d[tight], K, distortion, rvec, tvec)
            projected, _ = cv2.projectPoints(points_3d, rvec, tvec, K, distortion)
            errors = np.linalg.norm(projected.reshape(-1, 2) - points_2d, axis=1)
            threshold /= 2.0
        if config.refine_anneal_px > 0:
            # Support is still counted at the RANSAC threshold, with the final pose.
            inliers = np.flatnonzero(errors < config.reprojection_error_px).astype(np.int32)
    R, _ = cv2.Rodrigues(rvec)
    camera_from_world = pose_matrix(R, tvec.reshape(3))
    # Points behind the camera can still reproject close to their keypoints; they are no support.
    depth = points_3d[inliers] @ R[2] + tvec.reshape(3)[2]
    inliers = inliers[depth > 0]
    if len(inliers) < config.min_inliers:
        return _failure(f"{len(inliers)} inliers in front of the camera (< {config.min_inliers})", len(inliers))
    if not np.isfinite(camera_from_world).all():
        return _failure("non-finite pose")
    return PoseEstimate(True, camera_from_world, invert_pose(camera_from_world), len(inliers), inliers)


def accepted(num_inliers: int, num_matches: int, config) -> bool:
    """The acceptance test of a pose (``localizer.accept_*``): enough inliers, and enough of the
    matches: a wrong place gives a pose that a few matches agree with by chance."""
    if num_inliers < config.accept_min_inliers:
        return False
    return num_matches > 0 and num_inliers >= config.accept_min_inlier_ratio * num_matches


class PoseStage:
    """PnP on one place's (or the pooled) matches, then the acceptance test: ``solve`` gives the
    accepted :class:`PoseEstimate` or None and why, and the RANSAC iterations it was granted."""

    def __init__(self, pose_config, accept_config, profiler=None, clock=time.perf_counter):
        self.config = pose_config
        self.accept = accept_config
        self.profiler = profiler
        self.clock = clock

    def need(self, num_matches: int) -> int:
        """The inliers a pose of ``num_matches`` matches must have to be accepted."""
        accept = self.accept
        return max(self.config.min_inliers, accept.accept_min_inliers, int(np.ceil(accept.accept_min_inlier_ratio * num_matches)))

    def solve(self, points_2d, points_3d, quality, camera, label: str, deadline=None, iterations: int | None = None):
        """(estimate or None, why, RANSAC iterations granted). ``iterations``: the frame's RANSAC
        cap (the knobs', or what the time left allows)."""
        config = self.config
        if iterations is not None and iterations != config.iterations:
            config = dataclasses.replace(config, iterations=int(iterations))
        num_matches = len(points_2d)
        need = self.need(num_matches)
        if num_matches < need:
            return None, f"{label}: {num_matches} matches (< {need})", 0
        with self.profiler.stage("pnp") if self.profiler is not None else contextlib.nullcontext():
            estimate = estimate_pose(points_2d, points_3d, camera, config, quality=quality, need=need, deadline=deadline, clock=self.clock)
        granted = int(estimate.iterations or config.iterations)
        if not estimate.success:
            return None, f"{label}: {estimate.reason}", granted
        if not accepted(estimate.num_inliers, num_matches, self.accept):
            return (
                None,
                (
                    f"{label}: pose rejected ({estimate.num_inliers} inliers of {num_matches} matches; "
                    f"acceptance needs {self.accept.accept_min_inliers} and a ratio of {self.accept.accept_min_inlier_ratio})"
                ),
                granted,
            )
        return estimate, "", granted
