"""The tracked frame's second guided pass made cheap (issue 31): a tighter window
(``stream.refine_radius_scale``) and a PnP that refines the first pass's pose instead of RANSAC
(``stream.refine_seeded``), falling back to RANSAC when the seed is wrong."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from hierloc.config import Knobs, load_profile
from hierloc.features import Features
from hierloc.geometry import Camera, invert_pose, pose_error, pose_matrix
from hierloc.localize.clustering import Place
from hierloc.localize.governor import NoBudget
from hierloc.localize.places import Correspondences, Trial
from hierloc.localize.pose import PoseStage
from hierloc.profiler import Profiler
from hierloc.stream.guided import SeededPose, project_points, second_pass_due
from hierloc.stream.tracking import Tracker

CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def _rotation_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def _scene(num: int = 400, seed: int = 3):
    """A wall of ``num`` points 4-6 m in front of the true camera; keypoints at their true pixels
    (0.3 px noise) carrying their descriptors, a fifth of them with random descriptors (no match)."""
    rng = np.random.default_rng(seed)
    truth = pose_matrix(_rotation_y(2.0), [0.05, -0.02, 0.0])  # world_from_camera
    points_camera = np.column_stack([rng.uniform(-3, 3, num), rng.uniform(-2.2, 2.2, num), rng.uniform(4, 6, num)])
    xyz = points_camera @ truth[:3, :3].T + truth[:3, 3]
    descriptors = rng.integers(0, 256, (num, 128), dtype=np.uint8)
    uv, kept = project_points(xyz, invert_pose(truth), CAMERA, 0.0)
    keypoints = uv + rng.normal(scale=0.3, size=uv.shape)
    query = descriptors[kept].copy()
    noise = rng.random(len(kept)) < 0.2
    query[noise] = rng.integers(0, 256, (int(noise.sum()), 128), dtype=np.uint8)
    features = Features(keypoints, query, np.ones(len(kept), np.float32), CAMERA, 1.0)
    return truth, xyz, descriptors, features


class _Localizer:
    """What Tracker's guided passes read of a Localizer: a map, the profile, the pose stage."""

    def __init__(self, xyz, descriptors, **stream):
        profile = load_profile("default").replace(stream=stream)
        self.profile = profile
        self.map = SimpleNamespace(points_xyz=xyz, points_descriptor=descriptors, num_points=len(xyz))
        self.profiler = Profiler()
        pose = PoseStage(profile.pose, profile.localizer, self.profiler)
        self.search = SimpleNamespace(pose=pose, correspondences=Correspondences(xyz, 4 * len(xyz)))
        self.governor = None
        self.prior_source = None

    def close(self):
        pass


def _guided(**stream):
    """The tracked frame's guided passes from a prediction 1.5 degrees and 4 cm off the truth:
    (outcome, the truth, the tracker, the windows each pass matched in)."""
    truth, xyz, descriptors, features = _scene()
    tracker = Tracker(_Localizer(xyz, descriptors, refine_below_inliers=10_000, **stream))
    windows = []
    match = tracker.guided.match

    def spy(query, place, epsilon=0.0):
        windows.append(tracker.guided.radius)
        return match(query, place, epsilon)

    tracker.guided.match = spy
    predicted = truth @ pose_matrix(_rotation_y(1.5), [0.04, 0.0, 0.0])
    guide = tracker._guide(predicted, np.zeros(1, np.int32))
    place = Place(np.zeros(1, np.int32), np.arange(len(xyz), dtype=np.int32))
    budget = NoBudget(Knobs.of_profile(tracker.profile))
    return guide(features, [place], budget), truth, tracker, windows


def test_the_second_pass_matches_in_the_tighter_window_and_refines_the_first_pose():
    outcome, truth, tracker, windows = _guided(refine_radius_scale=0.5, refine_seeded=True)
    radius = tracker.profile.stream.search_radius_px
    assert windows == [radius, pytest.approx(radius * 0.5)]  # two passes, the second in half the window
    assert tracker.refine_pose.seeded == 1  # its pose refined from the first pass's, no RANSAC
    assert outcome is not None and outcome.path == "guided"
    dt, dr = pose_error(outcome.estimate.world_from_camera, truth)
    assert dt < 0.01 and dr < 0.1
    assert outcome.estimate.iterations == 0 and len(outcome.trials) == 2


def test_without_the_cuts_the_second_pass_is_the_first_passs_window_and_ransac():
    outcome, truth, tracker, windows = _guided(refine_radius_scale=1.0, refine_seeded=False)
    radius = tracker.profile.stream.search_radius_px
    assert windows == [radius, radius] and tracker.refine_pose.seeded == 0
    assert all(t.iterations > 1 for t in outcome.trials)  # RANSAC in both passes
    dt, dr = pose_error(outcome.estimate.world_from_camera, truth)
    assert dt < 0.01 and dr < 0.1


def test_seeded_same_accuracy_as_ransac_and_a_wrong_seed_falls_back_to_ransac():
    truth, xyz, descriptors, features = _scene()
    profile = load_profile("default")
    stage = PoseStage(profile.pose, profile.localizer)
    # the matches: every keypoint with its point (a fifth of them wrong descriptors but right points)
    uv, kept = project_points(xyz, invert_pose(truth), CAMERA, 0.0)
    points_2d, points_3d = features.keypoints, xyz[kept]
    rng = np.random.default_rng(5)
    wrong = rng.random(len(kept)) < 0.3  # 30 % outliers
    points_2d = points_2d.copy()
    points_2d[wrong] = rng.uniform([0, 0], [640, 480], size=(int(wrong.sum()), 2))
    quality = np.full(len(kept), 0.5, np.float32)
    ransac, _, _ = stage.solve(points_2d, points_3d, quality, CAMERA, "ransac")
    seeded_stage = SeededPose(stage)
    seeded_stage.seed = invert_pose(truth @ pose_matrix(_rotation_y(0.3), [0.01, 0.0, 0.0]))  # near: a first pass's pose
    seeded, _, granted = seeded_stage.solve(points_2d, points_3d, quality, CAMERA, "seeded")
    assert seeded_stage.seeded == 1 and granted == 1 and seeded_stage.seed is None  # one seed, one solve
    for estimate in (ransac, seeded):
        dt, dr = pose_error(estimate.world_from_camera, truth)
        assert dt < 0.01 and dr < 0.1
    assert abs(seeded.num_inliers - ransac.num_inliers) <= 2
    assert not wrong[seeded.inliers].any()
    # a seed 20 degrees off: hardly a match within the threshold, so RANSAC solves it
    seeded_stage.seed = invert_pose(truth @ pose_matrix(_rotation_y(20.0), [0.5, 0.0, 0.0]))
    fallback, _, granted = seeded_stage.solve(points_2d, points_3d, quality, CAMERA, "seeded")
    assert seeded_stage.seeded == 1 and granted > 1
    dt, _ = pose_error(fallback.world_from_camera, truth)
    assert dt < 0.01


class _Clock:
    """A fake clock (seconds) the budget reads: a test sets the time left before the deadline."""

    def __init__(self, now: float = 100.0):
        self.now = now

    def __call__(self) -> float:
        return self.now


def _first_pass(inliers: int, match_ms: float = 2.0, pnp_ms: float = 1.0):
    trial = Trial(3.0, 400, 4000, inliers, 1000, match_ms, pnp_ms)
    return SimpleNamespace(estimate=SimpleNamespace(num_inliers=inliers), trials=[trial])


def test_the_second_pass_is_skipped_only_when_the_budget_says_it_does_not_fit():
    config = load_profile("default").stream  # min_inliers 100, refine_below_inliers 300
    clock = _Clock()
    knobs = Knobs.of_profile(load_profile("default"))
    budget = NoBudget(knobs, deadline=clock.now + 0.010, clock=clock)  # 10 ms left
    assert second_pass_due(_first_pass(150), config, budget) is True  # 3 ms predicted: it fits
    assert second_pass_due(_first_pass(150, match_ms=8.0, pnp_ms=2.5), config, budget) is False  # 10.5 ms: it does not
    clock.now += 0.008  # 2 ms left: the 3 ms pass no longer fits ...
    assert second_pass_due(_first_pass(150), config, budget) is False
    assert second_pass_due(_first_pass(60), config, budget) is True  # ... unless the frame fails without it
    assert second_pass_due(_first_pass(300), config, budget) is None  # enough inliers: none wanted
    assert second_pass_due(SimpleNamespace(estimate=None, trials=[]), config, budget) is None
    assert second_pass_due(_first_pass(150, match_ms=1e6), config, NoBudget(knobs)) is True  # no deadline: it fits
    # under a governor's budget a pose of stream.budget_min_inliers (50) or more may stand without the second
    # pass (where the place search does not fit either): below 100 it is no longer forced, below 50 it is
    governed = NoBudget(knobs, deadline=clock.now + 0.002, clock=clock)  # 2 ms left
    governed.governor = object()
    assert second_pass_due(_first_pass(60), config, governed) is False
    assert second_pass_due(_first_pass(40), config, governed) is True
    assert second_pass_due(_first_pass(60, match_ms=0.5, pnp_ms=0.5), config, governed) is True  # 1 ms: it fits
    assert second_pass_due(_first_pass(60), config.__class__(**{**config.__dict__, "budget_min_inliers": 0}), governed) is True


def test_a_tracked_frame_past_its_budget_keeps_the_first_pass_pose():
    truth, xyz, descriptors, features = _scene()
    tracker = Tracker(_Localizer(xyz, descriptors, refine_below_inliers=10_000, min_inliers=20))
    predicted = truth @ pose_matrix(_rotation_y(1.5), [0.04, 0.0, 0.0])
    place = Place(np.zeros(1, np.int32), np.arange(len(xyz), dtype=np.int32))
    clock = _Clock()
    knobs = Knobs.of_profile(tracker.profile)
    passes = []
    run = tracker.refine_search.run
    tracker.refine_search.run = lambda *args: passes.append(1) or run(*args)
    outcome = tracker._guide(predicted, np.zeros(1, np.int32))(features, [place], NoBudget(knobs, clock.now - 1.0, clock))
    assert outcome is not None and not passes and tracker.second_passes_skipped == 1  # deadline passed: one pass
    assert len(outcome.trials) == 1
    outcome = tracker._guide(predicted, np.zeros(1, np.int32))(features, [place], NoBudget(knobs, clock.now + 1.0, clock))
    assert outcome is not None and passes == [1] and tracker.second_passes_skipped == 1  # a second left: two passes
    assert len(outcome.trials) == 2


@pytest.mark.parametrize(
    "inliers, budget_min, fits, kept",
    [
        (120, 50, True, True),  # stream.min_inliers or more: always the frame's
        (70, 50, False, True),  # fewer, but the budget has no place search left: it stands
        (70, 50, True, False),  # the place search fits: it runs
        (40, 50, False, False),  # under stream.budget_min_inliers: never
        (70, 0, False, False),  # 0: the rule is off
    ],
)
def test_a_weaker_guided_pose_stands_only_where_the_budget_cannot_afford_the_place_search(inliers, budget_min, fits, kept):
    config = load_profile("default").stream
    config = SimpleNamespace(min_inliers=config.min_inliers, budget_min_inliers=budget_min)
    tracker = SimpleNamespace(config=config, weak_guided_kept=0)
    asked = []

    def search_fits(points, keypoints):
        asked.append((points, keypoints))
        return fits

    budget = SimpleNamespace(search_fits=search_fits)
    place = Place(np.arange(3, dtype=np.int32), np.arange(800, dtype=np.int32))
    features = np.zeros((300, 2))  # len() is what the rule reads: 300 keypoints
    assert Tracker._guided_stands(tracker, inliers, place, features, budget) is kept
    assert tracker.weak_guided_kept == int(kept and inliers < config.min_inliers)
    if budget_min and config.budget_min_inliers <= inliers < config.min_inliers:
        assert asked == [(800, 300)]
    # without a budget (NoBudget: no deadline) the place search always fits: the weaker pose never stands
    assert Tracker._guided_stands(tracker, inliers, place, features, NoBudget(Knobs.of_profile(load_profile("default")))) is (
        inliers >= config.min_inliers
    )
