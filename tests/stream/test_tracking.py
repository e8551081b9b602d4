"""Issue 19, a camera stream: the tracker's decisions one by one (prior from covisibility, guided
search window, consistency rule, confirmation, drop after a jump, retrieval fallback) with
injected poses and stamps, then end to end on shared sequences."""

from __future__ import annotations

import importlib.util
import json
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import REPO, device, drop_folder_service

from hierloc.config import load_profile
from hierloc.features import Features
from hierloc.formats.poses import KEYS, encode, make_record
from hierloc.geometry import Camera, invert_pose, pose_matrix
from hierloc.localize.governor import Governor
from hierloc.localize.localizer import Result
from hierloc.map import Map
from hierloc.stream.guided import GuidedMatcher, project_points
from hierloc.stream.lookout import covisible_frames
from hierloc.stream.summary import stream_summary
from hierloc.stream.tracking import (
    MotionModel,
    StampedPose,
    Tracker,
    agrees,
    predict,
    stream_stamp,
    tracking_prior_frames,
)

CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def _rotation_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _pose(x: float, y: float = 0.0, z: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """world_from_camera: the camera at (x, y, z) looking along +z, turned about its optical axis."""
    return pose_matrix(_rotation_z(yaw_deg), [x, y, z])


def _line_map(num_keyframes: int = 6, points_per_keyframe: int = 20, seed: int = 0) -> Map:
    """Keyframes 1 m apart along x, looking along +z at a wall of points 5 m away; keyframe k
    observes its own points and those of keyframe k+1 (so covisibility is known exactly)."""
    rng = np.random.default_rng(seed)
    xyz, obs_keyframe, obs_point = [], [], []
    for k in range(num_keyframes):
        for _ in range(points_per_keyframe):
            p = len(xyz)
            xyz.append([k + rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0), 5.0])
            for seen in {k, min(k + 1, num_keyframes - 1)}:
                obs_keyframe.append(seen)
                obs_point.append(p)
    xyz = np.array(xyz)
    return Map.from_observations(
        [f"kf{k}.png" for k in range(num_keyframes)],
        [CAMERA],
        np.zeros(num_keyframes, np.int32),
        np.stack([_pose(float(k)) for k in range(num_keyframes)]),
        xyz,
        rng.integers(0, 256, (len(xyz), 128), dtype=np.uint8),
        np.array(obs_keyframe),
        np.array(obs_point),
        rng.uniform(0, 480, (len(obs_point), 2)),
    )


# --- the tracking prior ------------------------------------------------------------------------
def test_prior_frames_are_the_covisible_keyframes_then_the_nearest_to_the_prediction():
    map = _line_map()
    # points 40..59 belong to keyframe 2, seen by keyframes 2 and 3; one point of keyframe 4 (seen by 4, 5)
    inliers = np.concatenate([np.arange(40, 60), [80]])
    covisible = covisible_frames(map, inliers, 3)
    assert list(covisible[:2]) == [2, 3] and covisible[2] in (4, 5)
    assert list(covisible_frames(map, inliers, 2)) == [2, 3]
    assert len(covisible_frames(map, np.zeros(0, np.int64), 3)) == 0
    # the prediction is at keyframe 0: the nearest keyframes not among the covisible ones follow
    frames = tracking_prior_frames(map, np.arange(40, 60), _pose(0.1), 2, 2)
    assert list(frames) == [2, 3, 0, 1]
    assert frames.dtype == np.int32


def test_nearest_keyframes_weigh_the_viewing_direction_against_the_position():
    from hierloc.stream.lookout import nearest_keyframes

    turned = pose_matrix(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]), [0.0, 0.0, 0.0])  # looks along +x
    poses = np.stack([turned, _pose(0.0), _pose(0.5), _pose(3.0)])
    fake = SimpleNamespace(keyframe_world_from_camera=poses)
    # at the first keyframe's position, looking along +z: the +z keyframes 0 and 0.5 m away beat
    # the one in place that looks 90 degrees away (1.57 m at a metre per radian)
    assert nearest_keyframes(fake, _pose(0.0), 3).tolist() == [1, 2, 0]
    assert nearest_keyframes(fake, _pose(0.0), 3, metres_per_radian=0.1).tolist() == [1, 0, 2]
    assert len(nearest_keyframes(fake, _pose(0.0), 0)) == 0


# --- guided matching ----------------------------------------------------------------------------
def _wall(num: int = 40, seed: int = 1):
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(-2, 2, num), rng.uniform(-1.5, 1.5, num), np.full(num, 5.0)])
    descriptors = rng.integers(0, 256, (num, 128), dtype=np.uint8)
    return SimpleNamespace(points_xyz=xyz, points_descriptor=descriptors), xyz, descriptors


def _features(keypoints, descriptors):
    return Features(np.asarray(keypoints, np.float64), np.asarray(descriptors), np.ones(len(keypoints), np.float32), CAMERA, 1.0)


def test_guided_matching_compares_a_keypoint_only_with_points_in_its_window():
    fake_map, xyz, descriptors = _wall()
    profile = load_profile("default")
    camera_from_world = np.eye(4)
    uv, kept = project_points(xyz, camera_from_world, CAMERA, 0.0)
    assert len(kept) == len(xyz)  # all in front, inside the image
    matcher = GuidedMatcher(fake_map, profile.matching, 10.0, 100, len(xyz))
    place = SimpleNamespace(point_indices=np.arange(len(xyz)))
    # keypoints 6 px from their point's predicted pixel (inside the window) carry its descriptor;
    # the last keypoint carries point 0's descriptor but lies 40 px from it (outside)
    keypoints = np.vstack([uv[1:11] + [6.0, 0.0], uv[0] + [40.0, 0.0]])
    query = np.vstack([descriptors[1:11], descriptors[0]])
    matcher.prepare(_features(keypoints, query), camera_from_world)
    matches = matcher.match(query, place)
    found = dict(zip(matches.query.tolist(), matches.point.tolist()))
    for i in range(10):
        assert found.get(i) == i + 1
    assert 10 not in found or found[10] != 0  # its twin is out of the window
    assert matcher.last_candidates == len(xyz)
    # a wrong prediction (the camera 1 m to the side) moves every window away: few or no matches
    shifted = invert_pose(_pose(1.0))
    matcher.prepare(_features(keypoints, query), shifted)
    assert sum(1 for q, p in zip(*matcher.match(query, place)[:2]) if q < 10 and p == q + 1) == 0


def test_guided_matching_keeps_the_ratio_test_and_the_mutual_check_in_the_window():
    fake_map, xyz, descriptors = _wall(num=2)
    xyz[:] = [[0.0, 0.0, 5.0], [0.01, 0.0, 5.0]]  # two points 1 px apart: both in one window
    profile = load_profile("default")
    descriptors[0] = np.minimum(descriptors[0], 250)
    descriptors[1] = descriptors[0]
    descriptors[1, :4] += 2  # a near twin ...
    query = descriptors[:1].copy()
    query[0, :4] += 1  # ... and a keypoint halfway between: the ratio test must refuse it
    matcher = GuidedMatcher(fake_map, profile.matching, 10.0, 10, 2)
    place = SimpleNamespace(point_indices=np.arange(2))
    uv, _ = project_points(xyz, np.eye(4), CAMERA, 0.0)
    matcher.prepare(_features(uv[:1], query), np.eye(4))
    assert len(matcher.match(query, place)) == 0
    query[0, :4] -= 1  # on point 0 itself: a clear match
    assert matcher.match(query, place).point.tolist() == [0]
    # a twin just outside the window, within the 3 x 3 cells scanned: the wide ratio test refuses
    xyz[:] = [[0.0, 0.0, 5.0], [0.13, 0.0, 5.0]]  # 13 px apart, window 10 px
    descriptors[1] = descriptors[0]
    descriptors[1, :4] += 2
    query = descriptors[:1].copy()
    query[0, :4] += 1  # as near to the twin as to point 0
    for wide, expected in ((False, [0]), (True, [])):
        matcher = GuidedMatcher(fake_map, profile.matching, 10.0, 10, 2, wide_ratio=wide)
        uv, _ = project_points(xyz, np.eye(4), CAMERA, 0.0)
        matcher.prepare(_features(uv[:1], query), np.eye(4))
        assert matcher.match(query, place).point.tolist() == expected
    # mutual: two keypoints want point 0; only the nearer in descriptor space keeps it
    fake_map, xyz, descriptors = _wall(num=1)
    xyz[:] = [[0.0, 0.0, 5.0]]
    matcher = GuidedMatcher(fake_map, profile.matching, 10.0, 10, 1)
    close = descriptors[0].copy()
    close[0] ^= 1
    far = descriptors[0].copy()
    far[:64] ^= 0xFF
    uv, _ = project_points(xyz, np.eye(4), CAMERA, 0.0)
    matcher.prepare(_features(np.vstack([uv, uv + 2.0]), np.vstack([far, close])), np.eye(4))
    matches = matcher.match(np.vstack([far, close]), SimpleNamespace(point_indices=np.arange(1)))
    assert matches.query.tolist() == [1] and matches.point.tolist() == [0]


def _guided_reference(keypoints, query, uv, descriptors, radius, ratio, mutual, wide):
    """Guided matching written out pair by pair (numpy): the rules of hierloc.stream.guided."""
    shift = radius
    cells_of = lambda xy: np.floor((np.asarray(xy) + shift) / radius).astype(int)  # noqa: E731
    point_cell, key_cell = cells_of(uv), cells_of(keypoints)
    grid_w = int(np.ceil((CAMERA.width + 2 * radius) / radius))
    grid_h = int(np.ceil((CAMERA.height + 2 * radius) / radius))
    point_cell = np.column_stack([np.clip(point_cell[:, 0], 0, grid_w - 1), np.clip(point_cell[:, 1], 0, grid_h - 1)])
    dist = ((query[:, None, :].astype(np.float64) - descriptors[None, :, :].astype(np.float64)) ** 2).sum(-1)
    inside = ((keypoints[:, None, :] - uv[None, :, :]) ** 2).sum(-1) <= radius**2
    scanned = (np.abs(key_cell[:, None, :] - point_cell[None, :, :]) <= 1).all(-1)
    candidates = scanned & (inside | wide)
    point_best = np.where(inside & scanned, dist, np.inf).min(axis=0)
    found = {}
    for i in range(len(keypoints)):
        d = np.where(candidates[i], dist[i], np.inf)
        order = np.argsort(d, kind="stable")
        best, second = d[order[0]], d[order[1]] if len(d) > 1 else np.inf
        k = order[0]
        if not np.isfinite(best) or not inside[i, k] or not best < ratio**2 * second:
            continue
        if mutual and best > point_best[k]:
            continue
        found[i] = k
    return found


def test_guided_matching_equals_the_rules_written_out_with_many_keypoints_a_cell():
    # keypoints crowd the cells: the kernel scans a cell's keypoints four at a time
    rng = np.random.default_rng(3)
    fake_map, xyz, descriptors = _wall(num=300, seed=4)
    xyz[:, :2] *= 0.3  # ~150 x 110 px of the image: cells with four keypoints or more
    uv, kept = project_points(xyz, np.eye(4), CAMERA, 0.0)
    near = rng.integers(0, len(uv), 250)
    keypoints = uv[near] + rng.normal(0.0, 6.0, (len(near), 2))
    query = np.clip(descriptors[near].astype(np.int32) + rng.integers(-20, 21, (len(near), 128)), 0, 255).astype(np.uint8)
    place = SimpleNamespace(point_indices=kept)
    profile = load_profile("default")
    for wide in (False, True):
        matcher = GuidedMatcher(fake_map, profile.matching, 12.0, len(keypoints), len(xyz), wide_ratio=wide)
        assert matcher._sorted_descriptors.dtype == descriptors.dtype == np.uint8  # the rows as stored, widened as read
        matcher.prepare(_features(keypoints, query), np.eye(4))
        matches = matcher.match(query, place)
        expected = _guided_reference(keypoints, query, uv, descriptors[kept], 12.0, profile.matching.ratio, True, wide)
        assert matches.query.tolist() == sorted(expected)  # in keypoint order
        assert dict(zip(matches.query.tolist(), matches.point.tolist())) == {i: int(kept[k]) for i, k in expected.items()}
        assert len(expected) > 50


# --- the motion model and the consistency rule --------------------------------------------------
def test_constant_velocity_prediction():
    history = [StampedPose(0.0, _pose(0.0, yaw_deg=0.0)), StampedPose(0.1, _pose(0.2, yaw_deg=3.0))]
    predicted = predict(history, 0.2)
    np.testing.assert_allclose(predicted[:3, 3], [0.4, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(predicted[:3, :3], _rotation_z(6.0), atol=1e-9)
    np.testing.assert_allclose(predict(history[:1], 5.0), history[0].world_from_camera)
    model = MotionModel()
    assert not model and model.predict(1.0) is None
    model.add(history[0])
    assert model and model.agrees(_pose(0.05), 0.1, load_profile("default").stream)[0]


def test_consistency_rule():
    config = load_profile("default").stream.__class__(max_speed=2.0, max_angular_speed=90.0, max_deviation_m=0.1, max_acceleration=0.0)
    one = [StampedPose(0.0, _pose(0.0))]
    assert agrees(_pose(0.15), 0.1, one, config)[0]  # 1.5 m/s
    ok, why = agrees(_pose(0.5), 0.1, one, config)  # 5 m/s
    assert not ok and "max_speed" in why
    ok, why = agrees(_pose(0.0, yaw_deg=20.0), 0.1, one, config)  # 200 deg/s
    assert not ok and "rotation" in why
    # with a velocity known, the position must stay near the constant-velocity prediction
    two = [StampedPose(0.0, _pose(0.0)), StampedPose(0.1, _pose(0.1))]
    assert agrees(_pose(0.25), 0.2, two, config)[0]  # predicted 0.2, 0.05 off
    ok, why = agrees(_pose(0.05), 0.2, two, config)  # turned back: 0.15 m off the prediction
    assert not ok and "predicted position" in why
    assert not agrees(_pose(0.0), 0.0, [], config)[0]


def test_stamps_from_names():
    assert stream_stamp("1305031229.564425.jpg", 7, 0.2) == pytest.approx(1305031229.564425)
    assert stream_stamp("rgb/1305031229.5.png", 7, 0.2) == pytest.approx(1305031229.5)
    assert stream_stamp("000001.png", 3, 0.2) == pytest.approx(0.6)  # a frame number, not a time
    assert stream_stamp("frame", 2, 0.1) == pytest.approx(0.2)


# --- the tracker's decisions, with a scripted localizer -----------------------------------------
class ScriptedLocalizer:
    """What Tracker needs of a Localizer (``front``, ``reprior``, ``search_places``, ``finish``),
    answering from a script: ``poses[i]`` (world_from_camera or None), ``tracked_fails``: frames
    where the tracking prior finds no pose, ``inliers``: per frame. ``calls``: (frame, "tracking" |
    "retrieval") per place search; ``extracted``: frames whose features were extracted, once each."""

    def __init__(self, poses, tracked_fails=(), inliers=None, retrieved=(0, 1)):
        self.map = _line_map()
        self.profile = load_profile("default")
        self.search = SimpleNamespace(pose=None, correspondences=None)
        self.profiler = None
        self.governor = None
        self.poses = poses
        self.tracked_fails = set(tracked_fails)
        self.inliers = inliers or {}
        self.retrieved = np.asarray(retrieved, np.int32)
        self.calls = []  # (frame, "tracking" | "retrieval")
        self.extracted = []
        self._timings = {}
        self.relocalization_fits = True  # what the frame's budget says of the hierarchy after a failed tracked pass

    def front(self, frame, camera, prior_frames=None, deadline=None, setting=None, tracking=False, reduced=False):
        self.extracted.append(frame)
        self._timings = {"network": 0.0, "features": 30.0, "matching": 0.0, "pnp": 0.0, "total": 30.0}
        return self._front(frame, prior_frames, network=prior_frames is None)

    def reprior(self, front, prior_frames=None):
        return self._front(front.frame, prior_frames, network=prior_frames is None)

    def _front(self, frame, prior_frames, network: bool):
        if network:
            self._timings["network"] += 50.0
            self._timings["total"] += 50.0
        prior = np.asarray(prior_frames if prior_frames is not None else self.retrieved, np.int32)
        budget = SimpleNamespace(relocalization_fits=lambda points, keypoints, reextract=False: self.relocalization_fits)
        return SimpleNamespace(frame=frame, prior=prior, gray=np.full((4, 4), frame, np.uint8), budget=budget, places=[], features=[])

    def search_places(self, front, guide=None):
        path = "tracking" if guide is not None else "retrieval"
        frame = front.frame
        self.calls.append((frame, path))
        for stage, ms in (("matching", 5.0), ("pnp", 1.0), ("total", 10.0)):
            self._timings[stage] += ms
        pose = self.poses[frame]
        success = pose is not None and not (path == "tracking" and frame in self.tracked_fails)
        if not success:
            return SimpleNamespace(estimate=None, reason="no valid pose")
        inliers = self.inliers.get(frame, 100)
        return SimpleNamespace(estimate=SimpleNamespace(world_from_camera=pose, num_inliers=inliers), reason="")

    def finish(self, front, outcome):
        success = outcome.estimate is not None
        pose = outcome.estimate.world_from_camera if success else None
        return Result(
            success=success,
            world_from_camera=pose,
            camera_from_world=invert_pose(pose) if success else None,
            num_inliers=outcome.estimate.num_inliers if success else 0,
            num_matches=200,
            places_found=1,
            places_tried=1,
            prior_frames=front.prior,
            timings=dict(self._timings),
            num_prior_frames=2,
            epsilon=3.0,
            reason=outcome.reason,
            inlier_point_ids=np.arange(20, 40) if success else None,
        )

    def close(self):
        pass

    def enter_frame(self):  # the tracker's frame clock (Localizer.enter_frame): the script's totals stand
        pass

    def close_frame(self, result):
        return result

    def localize(self, frame, camera, prior_frames=None, deadline=None, setting=None, guide=None):
        front = self.front(frame, camera, prior_frames, deadline, setting, tracking=guide is not None)
        return self.finish(front, self.search_places(front, guide))


class GatedSource:
    """A retrieval prior source whose network finishes only when the test says so (``release``):
    ``seen`` holds the first pixel of every frame it was given (ScriptedLocalizer's gray is the frame number)."""

    def __init__(self, answer):
        self.answer = np.asarray(answer, np.int32)
        self.gate = threading.Event()
        self.seen = []

    def prior_frames(self, gray, num):
        self.seen.append(int(gray[0, 0]))
        assert self.gate.wait(10.0)
        return self.answer


def _background(answer, **config):
    localizer = ScriptedLocalizer(_smooth(12))
    localizer.prior_source = GatedSource(answer)
    return localizer, Tracker(localizer, _config(confirm=1, retrieval_every=3, **config))


def test_a_background_check_never_delays_the_tracked_frame_and_a_late_verdict_is_the_next_frames():
    # the check disagrees (frame 5 is not among the tracked ones, 1 and 2): relocalize, but only once it is known
    localizer, tracker = _background([5], nearest_frames=0, covisible_frames=2)
    results = _run(tracker, 3)  # 0: hierarchy; 1, 2 tracked; 3 is due
    results += [tracker.localize(3, CAMERA, stamp=0.3)]
    assert results[3].prior_used == "tracking" and tracker.check.pending  # tracked while the network runs
    assert localizer.prior_source.seen == [3]  # the check ran on frame 3's own image
    results += [tracker.localize(4, CAMERA, stamp=0.4)]  # not ready yet: frame 4 is tracked as usual
    assert results[4].prior_used == "tracking" and tracker.check.pending
    localizer.prior_source.gate.set()
    tracker.check._job[0].result(10.0)  # the verdict arrives during frame 4
    results += [tracker.localize(5, CAMERA, stamp=0.5)]
    assert results[5].prior_used == "retrieval"  # ... and is used for the next frame
    assert tracker.last_check.frame == 3 and not tracker.last_check.agrees
    assert [c for c in localizer.calls if c[1] == "retrieval"] == [(0, "retrieval"), (5, "retrieval")]
    assert localizer.extracted == list(range(6))
    tracker.close()


def test_the_check_starts_once_its_frame_is_done_and_not_on_a_frame_that_ran_the_network():
    # frame 3 is due: its place search runs before the check starts (the network does not share the
    # cores with the frame's own matching and PnP); the check then runs on frame 3's image
    localizer, tracker = _background([1, 2], nearest_frames=0, covisible_frames=2)
    localizer.prior_source.gate.set()
    pending_at_search = []
    search = localizer.search_places
    localizer.search_places = lambda front, guide=None: (pending_at_search.append(tracker.check.pending), search(front, guide))[1]
    _run(tracker, 4)
    assert pending_at_search == [False] * 4 and tracker.check.pending
    tracker.check._job[0].result(10.0)
    assert localizer.prior_source.seen == [3] and tracker.since_retrieval == 0
    tracker.close()
    # frame 3's tracked pass fails: it relocalizes with the network on the frame, and no check runs beside it
    localizer = ScriptedLocalizer(_smooth(8), tracked_fails={3})
    localizer.prior_source = GatedSource([1, 2])
    localizer.prior_source.gate.set()
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=3, nearest_frames=0, covisible_frames=2))
    results = _run(tracker, 5)
    assert results[3].prior_used == "retrieval" and results[3].timings["network"] == 50.0  # the network once, on the frame
    assert not tracker.check.pending and localizer.prior_source.seen == []
    assert [r.prior_used for r in results[4:]] == ["tracking"]
    tracker.close()


def test_an_agreeing_check_keeps_tracking_and_a_check_from_before_a_reset_is_dropped():
    localizer, tracker = _background([2, 4], nearest_frames=0, covisible_frames=2)  # shares frame 2 with the tracked ones
    localizer.prior_source.gate.set()
    results = []
    for i in range(9):  # real frames take longer than a check's thread needs to be scheduled: let it
        results.append(tracker.localize(i, CAMERA, stamp=0.1 * i))
        if tracker.check.pending:
            tracker.check._job[0].result(10.0)
    assert [r.prior_used for r in results] == ["retrieval"] + ["tracking"] * 8  # checks at 3 and 6 agreed
    assert localizer.prior_source.seen == [3, 6] and tracker.last_check.agrees
    # a check pending when the stream restarts (stamps go back) judges nothing in the new stream
    localizer, tracker = _background([5], nearest_frames=0, covisible_frames=2)
    _run(tracker, 4)
    assert tracker.check.pending
    localizer.prior_source.gate.set()
    restarted = tracker.localize(0, CAMERA, stamp=0.0)  # a new stream: the hierarchy anyway (after the pending job)
    assert restarted.prior_used == "retrieval" and not tracker.check.pending
    assert tracker.last_check is None  # the old stream's check was dropped, not judged
    after = [tracker.localize(i, CAMERA, stamp=0.1 * i) for i in range(1, 3)]
    assert [r.prior_used for r in after] == ["tracking", "tracking"]  # the old stream's disagreement is not this one's
    tracker.close()


def test_without_background_checks_the_check_frame_runs_the_hierarchy():
    localizer, tracker = _background([5], background_check=False)
    localizer.prior_source.gate.set()
    results = _run(tracker, 4)
    assert [r.prior_used for r in results] == ["retrieval", "tracking", "tracking", "retrieval"]
    assert tracker.check is None and localizer.prior_source.seen == []


def _run(tracker, count, dt=0.1, start=0):
    return [tracker.localize(i, CAMERA, stamp=i * dt) for i in range(start, start + count)]


def _smooth(count, speed=1.0, dt=0.1):
    return [_pose(speed * i * dt) for i in range(count)]


def _config(**values):
    return load_profile("default").replace(stream=values).stream


def test_a_relocalization_is_confirmed_by_successive_agreeing_poses_and_then_tracked():
    localizer = ScriptedLocalizer(_smooth(8))
    tracker = Tracker(localizer, _config(confirm=3, retrieval_every=0))
    results = _run(tracker, 8)
    assert [r.consistent for r in results] == [False, False, True, True, True, True, True, True]
    assert [r.tracking_state for r in results[:3]] == ["relocalizing", "relocalizing", "tracking"]
    assert [r.prior_used for r in results] == ["retrieval"] * 3 + ["tracking"] * 5  # no tracking from unconfirmed poses
    assert [r.predicted_from for r in results[:2]] == ["none", "none"] and results[3].predicted_from == "motion"
    assert tracker.tracking_share == pytest.approx(5 / 8)
    tracker = Tracker(ScriptedLocalizer(_smooth(3)), _config(confirm=1, retrieval_every=0))
    assert _run(tracker, 1)[0].consistent is True  # confirm 1: a pose stands alone


def test_a_jump_is_not_published_consistent_and_the_tracker_relocalizes():
    poses = _smooth(6) + [_pose(30.0 + 0.1 * i) for i in range(6)]  # kidnapped after frame 5
    localizer = ScriptedLocalizer(poses)
    tracker = Tracker(localizer, _config(confirm=3, max_inconsistent=3, retrieval_every=0))
    results = _run(tracker, 12)
    jump = results[6:]
    assert [r.consistent for r in jump] == [False, False, True, True, True, True]
    # the jump frame's tracked pose is off the motion model: the hierarchy runs on that frame ...
    assert (6, "tracking") in localizer.calls and (6, "retrieval") in localizer.calls and jump[0].prior_used == "retrieval"
    assert [r.prior_used for r in jump[1:3]] == ["retrieval", "retrieval"]  # ... and after it, until confirmed
    assert jump[3].prior_used == "tracking"
    assert all(r.tracking_state == "relocalizing" for r in jump[:2])


def test_the_motion_model_is_dropped_after_inconsistent_frames():
    # frames 3.. are failures: after max_inconsistent of them the motion model is gone (lost)
    poses = _smooth(3) + [None] * 4 + [_pose(50.0), _pose(50.1)]
    tracker = Tracker(ScriptedLocalizer(poses), _config(confirm=2, max_inconsistent=3, retrieval_every=0))
    results = _run(tracker, 9)
    assert [r.tracking_state for r in results[3:7]] == ["relocalizing", "relocalizing", "lost", "lost"]
    # a pose far from the old track after the drop: a fresh relocalization, confirmed by the next
    assert results[7].consistent is False and results[8].consistent is True


def test_a_failed_tracked_frame_is_relocalized_on_the_same_frame():
    localizer = ScriptedLocalizer(_smooth(6), tracked_fails={4})
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=0))
    results = _run(tracker, 6)
    assert results[4].success and results[4].prior_used == "retrieval"
    assert (4, "tracking") in localizer.calls and (4, "retrieval") in localizer.calls
    assert localizer.extracted.count(4) == 1  # relocalized with the features already extracted
    assert localizer.extracted == list(range(6))  # one extraction a frame
    # both tries are the frame's time: features once, the network once, two place searches
    assert results[4].timings["total"] == pytest.approx(30.0 + 10.0 + 50.0 + 10.0)
    assert results[4].timings["features"] == pytest.approx(30.0) and results[4].timings["network"] == pytest.approx(50.0)
    # the relocalized pose agrees with the motion model: the next frame tracks from it
    assert results[4].consistent is True and results[5].prior_used == "tracking"


def test_a_failed_tracked_frame_relocalizes_only_when_the_budget_predicts_it_fits():
    localizer = ScriptedLocalizer(_smooth(6), tracked_fails={4})
    localizer.relocalization_fits = False
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=0))
    results = _run(tracker, 6)
    assert (4, "retrieval") not in localizer.calls and not results[4].success  # one search of the tracked places
    assert "cannot fit in the budget" in results[4].reason and results[4].timings["network"] == 0.0
    assert results[5].prior_used == "retrieval"  # the next frame runs the hierarchy


def test_retrieval_runs_every_n_frames_after_low_inliers_and_when_the_check_disagrees():
    localizer = ScriptedLocalizer(_smooth(12), inliers={3: 10})
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=4, min_inliers=30))
    results = _run(tracker, 12)
    used = [r.prior_used for r in results]
    # 0: no state; 3 tracked with 10 inliers -> 4 retrieval; checks every 4th frame after
    assert (
        used
        == ["retrieval", "tracking", "tracking", "tracking", "retrieval", "tracking", "tracking", "tracking", "retrieval"]
        + ["tracking"] * 3
    )
    # (c): the check's prior frames share none with the tracked ones and its pose is off the motion
    # model (a jump of 2 m): the next frame looks again
    jumped = _smooth(8)
    jumped[3] = _pose(2.0)
    localizer = ScriptedLocalizer(jumped, retrieved=(5,))
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=3, nearest_frames=0, covisible_frames=2))
    used = [r.prior_used for r in _run(tracker, 8)]
    assert used[:5] == ["retrieval", "tracking", "tracking", "retrieval", "retrieval"]
    # ... but a pose where tracking would have been is the tracked place, whatever frames found it:
    # tracking goes on (the corridor: a second relocalization after each of its 7 disagreeing checks, each 2.4x a SIFT)
    localizer = ScriptedLocalizer(_smooth(8), retrieved=(5,))
    tracker = Tracker(localizer, _config(confirm=1, retrieval_every=3, nearest_frames=0, covisible_frames=2))
    used = [r.prior_used for r in _run(tracker, 8)]
    assert used[:5] == ["retrieval", "tracking", "tracking", "retrieval", "tracking"]


def test_a_relocalization_under_min_inliers_is_tracked_from_when_it_has_relocalized_min_inliers():
    # frame 3's tracked pass finds no pose: it relocalizes on the same frame, with 40 inliers (min_inliers 100)
    def used(relocalized_min_inliers, inliers):
        localizer = ScriptedLocalizer(_smooth(7), tracked_fails={3}, inliers=inliers)
        config = _config(confirm=1, retrieval_every=0, min_inliers=100, relocalized_min_inliers=relocalized_min_inliers)
        results = _run(Tracker(localizer, config), 7)
        assert results[3].prior_used == "retrieval" and results[3].consistent
        return [r.prior_used for r in results[3:]]

    # at 30 the 40-inlier relocalization is tracked from: the hierarchy does not run again on frame 4
    assert used(30, {3: 40}) == ["retrieval"] + ["tracking"] * 3
    # ... a 20-inlier one is not, nor one at 100 (the bar itself): the hierarchy again
    assert used(30, {3: 20}) == ["retrieval", "retrieval", "tracking", "tracking"]
    assert used(100, {3: 40}) == ["retrieval", "retrieval", "tracking", "tracking"]
    # a tracked frame under min_inliers still sends the next frame to the hierarchy (rule (a))
    localizer = ScriptedLocalizer(_smooth(5), inliers={2: 40})
    config = _config(confirm=1, retrieval_every=0, min_inliers=100, relocalized_min_inliers=30)
    assert [r.prior_used for r in _run(Tracker(localizer, config), 5)] == ["retrieval", "tracking", "tracking", "retrieval", "tracking"]


def test_stamps_that_go_back_start_a_new_stream():
    tracker = Tracker(ScriptedLocalizer(_smooth(6)), _config(confirm=1, retrieval_every=0))
    _run(tracker, 3)
    assert tracker.localize(3, CAMERA, stamp=0.0).prior_used == "retrieval"


# --- records, the bridge, the governor ----------------------------------------------------------
def test_records_carry_the_stream_state_and_the_bridge_skips_unconfirmed_poses():
    tracker = Tracker(ScriptedLocalizer(_smooth(4)), _config(confirm=2, retrieval_every=0))
    results = _run(tracker, 3)
    records = [json.loads(encode(make_record(i, f"{i}", i * 0.1, 1.0, 0, r.to_dict(), {}))) for i, r in enumerate(results)]
    for record in records:
        assert set(KEYS) <= set(record)
    assert [r["consistent"] for r in records] == [False, True, True]
    assert [r["prior_used"] for r in records] == ["retrieval", "retrieval", "tracking"]
    assert records[2]["tracking_state"] == "tracking" and records[2]["predicted_from"] == "motion"
    single = make_record(0, "x", 0.0, 0.0, 0, {"success": False}, {}, context={"prior": "retrieval"})
    assert single["consistent"] is None and single["tracking_state"] is None and single["prior_used"] == "retrieval"
    spec = importlib.util.spec_from_file_location("hierloc_bridge", REPO / "deploy" / "ros2" / "hierloc_bridge.py")
    bridge = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bridge)
    assert bridge.record_to_message_fields(records[0]) is None  # unconfirmed: not a pose
    assert bridge.record_to_message_fields(records[1]) is not None
    assert bridge.record_to_message_fields(dict(records[1], consistent=None)) is not None  # a single frame
    summary = stream_summary(records)
    assert summary["tracking_share"] == pytest.approx(1 / 3, abs=1e-4) and summary["unconfirmed_poses"] == 1


def test_the_governor_predicts_the_tracking_path_without_the_network():
    profile = load_profile("default").replace(governor={"enabled": True})
    governor = Governor(profile, device=device(), with_network=True)
    hierarchy = governor.predicted_ms().copy()
    governor.begin_frame(tracking=True)
    assert governor.tracking
    tracked = governor.predicted_ms()
    assert (tracked < hierarchy).all()
    # the tracked frames' measurements correct the tracking model only
    governor.observe({"features": 400.0, "matching": 1.0, "pnp": 1.0, "total": 402.0})
    governor.begin_frame(tracking=False)
    np.testing.assert_allclose(governor.predicted_ms(), hierarchy)


# --- end to end on shared sequences ---------------------------------------------------------------
def _sequence(dataset, name: str, map_images):
    """A small map (retrieval descriptors included) of ``map_images`` of the dataset, and its
    queries between the first and last map image, in name order (= time order here)."""
    from hierloc.build.builder import build_map
    from hierloc.formats.dataset import load_dataset

    root = dataset(name)
    images, queries, gt = load_dataset(root)
    chosen = map_images(images)
    built, _ = build_map(chosen, load_profile("default"), progress=False, retrieval=True)
    first, last = chosen[0].name, chosen[-1].name
    inside = sorted((n, c) for n, _, c in queries if first < n < last)
    return built, root / "images", inside, gt


@pytest.fixture(scope="module")
def kitti(dataset):
    """kitti07: 12 keyframes (frames 0-22, even) and the 11 odd frames between them."""
    return _sequence(dataset, "kitti07", lambda images: images[:12])


@pytest.fixture(scope="module")
def tum(dataset):
    """tum_rpy: 12 keyframes every 8th frame (~3.2 s) and the ~16 queries between them."""
    return _sequence(dataset, "tum_rpy", lambda images: images[:48:4])


def _records(built, images, queries, gt, tmp_path, stream: bool, label: str):
    from hierloc.stream.replay import replay

    out = tmp_path / f"{label}.jsonl"
    report = replay(built, images, out, queries=queries, gt=gt, progress=False, stream=stream)
    return report, [json.loads(line) for line in out.read_text().splitlines()]


def _check_stream(per_frame, stream, threshold_m, spare: int = 0):
    """``spare``: queries the stream may lose at ``threshold_m`` (none at twice it)."""

    def recall(records, threshold=threshold_m):
        return sum(1 for r in records if r["success"] and r["position_error_m"] <= threshold) / len(records)

    assert recall(stream) >= recall(per_frame) - spare / len(stream)
    assert recall(stream, 2 * threshold_m) >= recall(per_frame, 2 * threshold_m)
    assert all(r["consistent"] is None and r["tracking_state"] is None for r in per_frame)
    assert all(r["prior_used"] == "retrieval" for r in per_frame)
    # no pose more than 0.5 m off is marked consistent; unconfirmed ones are marked so
    assert not [r["name"] for r in stream if r["consistent"] and r["position_error_m"] > 0.5]
    tracked = [r for r in stream if r["prior_used"] == "tracking"]
    assert tracked and all(r["timings_ms"].get("network", 0.0) == 0.0 for r in tracked)
    assert all(r["tracking_state"] in ("tracking", "relocalizing", "lost") for r in stream)


@pytest.mark.slow
def test_kitti07_in_order_and_spliced_with_a_jump(kitti, tmp_path, run_hierloc):
    built, images, queries, gt = kitti
    assert len(queries) >= 10
    per_frame_report, per_frame = _records(built, images, queries, gt, tmp_path, False, "frames")
    stream_report, stream = _records(built, images, queries, gt, tmp_path, True, "stream")
    _check_stream(per_frame, stream, 0.25)
    assert stream_report["stream"]["tracking_share"] >= 0.5
    assert [r["consistent"] for r in stream[:3]] == [False, False, True]  # stream.confirm 3
    # spliced: frames 1-9, then 17-21 (~6.5 m on, 0.2 s later): a correct pose within 3 frames,
    # none of the wrong ones consistent, and tracking again once confirmed
    spliced = queries[:5] + queries[8:]
    _, records = _records(built, images, spliced, gt, tmp_path, True, "spliced")
    after = records[5:]
    assert any(r["success"] and r["position_error_m"] < 0.25 for r in after[:3])
    assert not [r for r in records if r["consistent"] and r["position_error_m"] > 0.5]
    assert after[0]["consistent"] is False
    # the command line: replay --stream writes the same kind of records and the stream summary
    built.save(tmp_path / "map")
    listing = tmp_path / "queries.txt"
    listing.write_text("".join(f"{n} {c.to_string()}\n" for n, c in queries[:4]))
    status, out, err = run_hierloc(
        "replay", "--map", tmp_path / "map", "--images", images, "--queries", listing, "--out", tmp_path / "cli.jsonl", "--stream"
    )
    assert status == 0, err
    assert json.loads(out)["stream"]["frames"] == 4


@pytest.mark.slow
def test_tum_rpy_in_time_order(tum, tmp_path):
    built, images, queries, gt = tum
    assert len(queries) >= 10
    _, per_frame = _records(built, images, queries, gt, tmp_path, False, "frames")
    _, stream = _records(built, images, queries, gt, tmp_path, True, "stream")
    # one query: a relocalization after a weak tracked frame extracts at the tracking rung (stream.relocalize_at_rung),
    # here 66 inliers and 5.2 cm off against 63 and 4.7 cm at the full setting (tum_rpy_split's stream gained 2 queries at 5 cm)
    _check_stream(per_frame, stream, 0.05, spare=1)


# --- where it runs ----------------------------------------------------------------------------------
def test_spliced_order_jumps_ahead_and_keeps_the_original_positions():
    from hierloc.bench.tracking import spliced_order

    order = spliced_order(10, 3, 2)
    assert [q for q, _ in order] == [0, 1, 2, 5, 6, 7, 0, 1, 2, 5]
    assert [p for _, p in order] == list(range(10))


def test_serve_tracks_played_sequences_and_cameras_not_the_drop_folder(tmp_path):
    import cv2

    from hierloc.serve.service import tracks_source
    from hierloc.serve.sources import FolderSource, ImageSequenceSource

    profile = load_profile("default")
    watch = tmp_path / "incoming"
    watch.mkdir()
    folder = FolderSource(watch, None, False, 0.02, 1 << 24)
    played = ImageSequenceSource([], 10.0)
    no_flag = SimpleNamespace(stream=None)
    assert tracks_source(no_flag, profile, played) and not tracks_source(no_flag, profile, folder)
    assert tracks_source(SimpleNamespace(stream=True), profile, folder)
    assert not tracks_source(SimpleNamespace(stream=False), profile, played)
    assert not tracks_source(no_flag, profile.replace(stream={"enabled": False}), played)

    class StampedTracker:
        tracks = True
        tracking_share = 0.5

        def __init__(self):
            self.profile = profile
            self.num_prior_frames, self.epsilon = 10, 3.0
            self.stamps = []

        def localize(self, image, camera, stamp=None):
            self.stamps.append(stamp)
            result = ScriptedLocalizer([_pose(0.0)]).localize(0, camera)
            result.prior_used, result.tracking_state, result.consistent = "tracking", "tracking", True
            return result

    cv2.imwrite(str(watch / "a.png"), np.full((48, 64), 200, np.uint8))
    tracker = StampedTracker()
    service = drop_folder_service(tracker, Camera("PINHOLE", 64, 48, (50, 50, 32, 24)), watch, tmp_path / "poses.jsonl")
    try:
        record = service.process(watch / "a.png")
        assert tracker.stamps and tracker.stamps[0] == pytest.approx(record["capture_time"], abs=1e-3)
        assert record["prior_used"] == "tracking" and record["consistent"] is True
        assert "50% tracked" in service.status_line()
    finally:
        service.close()


# --- odometry input (item 6) ----------------------------------------------------------------------
def _measurement(stamp, dx=0.0, yaw_deg=0.0, **extra):
    from hierloc.geometry import rotmat_to_qvec

    message = {"schema": "hierloc-odometry", "version": 1, "stamp": stamp, "translation": [dx, 0.0, 0.0]}
    message["quaternion_wxyz"] = rotmat_to_qvec(_rotation_z(yaw_deg)).tolist()
    message.update(extra)
    return json.dumps(message).encode()


def test_odometry_track_interpolates_the_motion_between_stamps():
    from hierloc.serve.odometry import OdometryError, OdometryTrack, parse_measurement

    track = OdometryTrack()
    for i in range(4):
        track.add(*parse_measurement(_measurement(i * 0.1, dx=0.5 if i else 0.0)))  # 5 m/s along x
    np.testing.assert_allclose(track.relative(0.0, 0.3)[:3, 3], [1.5, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(track.relative(0.05, 0.25)[:3, 3], [1.0, 0.0, 0.0], atol=1e-9)
    assert track.relative(-1.0, 0.2) is None and track.relative(0.0, 1.0) is None  # outside what was received
    with pytest.raises(OdometryError, match="not after"):
        track.add(0.2, np.eye(4))
    for bad, why in (
        (b"{", "JSON"),
        (json.dumps({"schema": "other"}).encode(), "hierloc-odometry"),
        (_measurement(1.0, quaternion_wxyz=[0, 0, 0, 0]), "non-zero"),
        (_measurement(1.0, translation=[1.0, 2.0]), "3 numbers"),
        (_measurement(float("nan")), "finite"),
    ):
        with pytest.raises(OdometryError, match=why):
            parse_measurement(bad)


def test_odometry_datagrams_predict_the_stream(tmp_path):
    import socket
    import time

    from hierloc.serve.odometry import OdometryError, open_odometry

    with pytest.raises(OdometryError, match="unix:PATH"):
        open_odometry("tcp:1234")
    (tmp_path / "file").write_text("x")
    with pytest.raises(OdometryError, match="not a socket"):
        open_odometry(f"unix:{tmp_path / 'file'}")
    odometry = open_odometry(f"unix:{tmp_path / 'odom.sock'}")
    try:
        sender = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        # the camera moves 1 m per 0.1 s but stood still before: constant velocity would say 0
        for i, dx in enumerate([0.0, 0.0, 0.0, 1.0, 1.0]):
            sender.sendto(_measurement(i * 0.1, dx=dx), str(tmp_path / "odom.sock"))
        sender.sendto(b"garbage", str(tmp_path / "odom.sock"))
        sender.close()
        deadline = time.monotonic() + 5.0
        while (odometry.received < 5 or odometry.rejected < 1) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert odometry.received == 5 and odometry.rejected == 1
        poses = [_pose(0.0), _pose(0.0), _pose(0.0), _pose(1.0), _pose(2.0)]
        tracker = Tracker(ScriptedLocalizer(poses), _config(confirm=2, retrieval_every=0, max_deviation_m=0.1), odometry=odometry)
        results = _run(tracker, 5)
        assert [r.predicted_from for r in results] == ["none", "none", "odometry", "odometry", "odometry"]
        assert results[3].consistent and results[4].consistent  # the jump in speed is what odometry measured
        plain = Tracker(ScriptedLocalizer(poses), _config(confirm=2, retrieval_every=0, max_deviation_m=0.1))
        assert _run(plain, 5)[3].consistent is False  # without odometry: 1 m off the constant velocity
    finally:
        odometry.close()
    assert not (tmp_path / "odom.sock").exists()


def test_wrong_relocalizations_that_agree_do_not_confirm_a_chain():
    """Issue 28 item 15: after a jump, relocalizations with few inliers (23: a wrong place) agree with
    each other, but a chain is confirmed only by poses with stream.min_inliers inliers that share
    inlier points (the same place seen): no wrong pose is published consistent."""
    poses = _smooth(6) + [_pose(30.0 + 0.1 * i) for i in range(6)]
    weak = {i: 23 for i in range(6, 12)}
    tracker = Tracker(ScriptedLocalizer(poses, inliers=weak), _config(confirm=3, max_inconsistent=3, retrieval_every=0))
    results = _run(tracker, 12)
    assert [r.consistent for r in results[6:]] == [False] * 6
    assert all(r.tracking_state == "relocalizing" for r in results[6:])
    # strong poses that see disjoint points (each frame another place) do not confirm either
    localizer = ScriptedLocalizer(poses)
    original = localizer.finish  # what the tracker's frame ends with (it composes front / search / finish)

    def elsewhere(front, outcome):
        result = original(front, outcome)
        if front.frame >= 6 and result.success:
            result.inlier_point_ids = np.arange(1000 * front.frame, 1000 * front.frame + 20)
        return result

    localizer.finish = elsewhere
    results = _run(Tracker(localizer, _config(confirm=3, max_inconsistent=3, retrieval_every=0)), 12)
    assert not any(r.consistent for r in results[6:])
    # the same chain with enough inliers and shared points is confirmed, as before
    results = _run(Tracker(ScriptedLocalizer(poses), _config(confirm=3, max_inconsistent=3, retrieval_every=0)), 12)
    assert [r.consistent for r in results[6:]] == [False, False, True, True, True, True]


class _ShrunkLocalizer(ScriptedLocalizer):
    """ScriptedLocalizer whose frames ran at ``setting`` (the knobs a governor chose), under a
    stand-in governor when ``governed``."""

    def __init__(self, poses, setting, governed=True, **kw):
        super().__init__(poses, **kw)
        self.setting = setting
        self.governor = SimpleNamespace() if governed else None

    def finish(self, front, outcome):
        result = super().finish(front, outcome)
        result.setting = dict(self.setting)
        return result


@pytest.mark.parametrize(
    "setting, governed, confirmed",
    [
        ({"resize_max": 240, "max_keypoints": 500}, True, True),  # the budget shrank the frame: 60 inliers confirm
        ({"resize_max": 640, "max_keypoints": 1000}, True, True),  # fewer keypoints alone shrink it too
        ({"resize_max": 640, "max_keypoints": 2000}, True, False),  # the profile's own frame: min_inliers (100)
        ({"resize_max": 240, "max_keypoints": 500}, False, False),  # no governor: min_inliers
    ],
)
def test_a_chain_of_frames_a_budget_shrank_confirms_with_budget_min_inliers(setting, governed, confirmed):
    """Issue 31: under half the free stream's p50, kitti07's 240 x 72 relocalizations had 50-110
    inliers, 1-4 cm off, and a chain of them waited 57 frames for three of 100: a frame the governor
    shrank needs ``stream.budget_min_inliers`` (50) to confirm a chain and to be tracked from."""
    poses = _smooth(8)
    weak = {i: 60 for i in range(8)}
    tracker = Tracker(_ShrunkLocalizer(poses, setting, governed, inliers=weak), _config(confirm=3, retrieval_every=0))
    results = _run(tracker, 8)
    if confirmed:
        assert [r.consistent for r in results[:4]] == [False, False, True, True]
        assert results[3].prior_used == "tracking"  # tracked from the confirmed chain, not relocalized again
    else:
        assert not any(r.consistent for r in results)
    # under budget_min_inliers nothing confirms, shrunk or not
    weaker = {i: 40 for i in range(8)}
    tracker = Tracker(_ShrunkLocalizer(poses, setting, governed, inliers=weaker), _config(confirm=3, retrieval_every=0))
    assert not any(r.consistent for r in _run(tracker, 8))


def test_the_inlier_bar_is_budget_min_inliers_only_where_a_governor_shrank_the_frame():
    profile = load_profile("default")  # features 640 px, 2,000 keypoints; stream min 100, budget min 50

    def bar(setting, governed=True, **stream):
        config = profile.replace(stream=stream).stream
        tracker = SimpleNamespace(
            config=config, governor=SimpleNamespace() if governed else None, localizer=SimpleNamespace(profile=profile)
        )
        return Tracker._inlier_bar(tracker, setting)

    assert bar({"resize_max": 240, "max_keypoints": 2000}) == 50
    assert bar({"resize_max": 640, "max_keypoints": 500}) == 50
    assert bar({"resize_max": 640, "max_keypoints": 2000}) == 100
    assert bar({}) == 100  # no setting recorded: the profile's bar
    assert bar({"resize_max": 240, "max_keypoints": 500}, governed=False) == 100
    assert bar({"resize_max": 240, "max_keypoints": 500}, budget_min_inliers=0) == 100  # 0: the rule is off
    assert bar({"resize_max": 240, "max_keypoints": 500}, budget_min_inliers=120) == 100  # never above min_inliers


def test_the_background_check_holds_a_core_and_settles_without_taking_its_verdict(monkeypatch):
    """While the check's network runs, the frame's split kernels get no second core
    (:func:`hierloc.threads.holding_a_core`); ``settle`` waits for the check and leaves its verdict to ``take``."""
    from hierloc import threads
    from hierloc.stream.lookout import BackgroundCheck

    monkeypatch.setattr(threads, "_split_pool", None)
    monkeypatch.setattr(threads, "_split_decided", False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 2)  # a pool to withhold, whatever this machine has
    release, inside = threading.Event(), []

    class Source:
        def prior_frames(self, gray, num):
            inside.append(threads.second_core())
            release.wait(5)
            return np.arange(num)

    check = BackgroundCheck(Source(), 3)
    try:
        check.settle()  # nothing pending: returns at once
        assert check.start(np.zeros((4, 4), np.uint8), 7, 0, np.arange(2))
        assert check.take() is None  # still running
        threading.Timer(0.05, release.set).start()
        check.settle()
        assert check.pending  # settled, not taken
        verdict = check.take()
    finally:
        release.set()
        check.close()
    assert inside == [None] and threads.second_core() is not None
    assert verdict is not None and verdict.frame == 7 and list(verdict.retrieved) == [0, 1, 2]
    assert not check.pending and threads._background_jobs == 0


@pytest.mark.skipif(not hasattr(__import__("os"), "setpriority"), reason="per-thread nice values are a POSIX call")
def test_the_background_check_runs_its_network_at_a_lower_priority_than_the_frame():
    """Issue 31: the periodic check's network yields the cores to the frame's SIFT (its thread at nice
    CHECK_NICE); the frame's own thread keeps its priority."""
    import os

    from hierloc.stream.lookout import CHECK_NICE, BackgroundCheck

    seen = []

    class Source:
        def prior_frames(self, gray, num):
            seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
            return np.arange(num)

    own = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    check = BackgroundCheck(Source(), 3)
    try:
        assert check.start(np.zeros((4, 4), np.uint8), 0, 0, np.arange(2))
        verdict = check.take(wait=True)
    finally:
        check.close()
    assert verdict is not None and list(verdict.retrieved) == [0, 1, 2] and verdict.agrees
    assert seen == [CHECK_NICE] and own < CHECK_NICE
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == own
