"""A pose hint starts tracking without retrieval (issue 29): Tracker.set_initial_pose, a hint on the
odometry input, serve --initial-pose's parser."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from hierloc.config import load_profile
from hierloc.geometry import Camera, invert_pose, pose_matrix
from hierloc.localize.localizer import Result
from hierloc.map import Map
from hierloc.serve.odometry import OdometryTrack, parse_initial_pose, parse_message
from hierloc.stream.tracking import Tracker

CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def _pose(x: float) -> np.ndarray:
    return pose_matrix(np.eye(3), [x, 0.0, 0.0])


def _line_map(num_keyframes: int = 6) -> Map:
    """Keyframes 1 m apart along x, each observing its own 20 points of a wall 5 m away."""
    rng = np.random.default_rng(0)
    xyz = np.array([[k + rng.uniform(-0.5, 0.5), rng.uniform(-1, 1), 5.0] for k in range(num_keyframes) for _ in range(20)])
    obs_keyframe = np.repeat(np.arange(num_keyframes), 20)
    return Map.from_observations(
        [f"kf{k}.png" for k in range(num_keyframes)],
        [CAMERA],
        np.zeros(num_keyframes, np.int32),
        np.stack([_pose(float(k)) for k in range(num_keyframes)]),
        xyz,
        rng.integers(0, 256, (len(xyz), 128), dtype=np.uint8),
        obs_keyframe,
        np.arange(len(xyz)),
        rng.uniform(0, 480, (len(xyz), 2)),
    )


class Scripted:
    """A localizer that finds ``poses[frame]`` whichever prior it is given; records how it was asked."""

    def __init__(self, poses):
        self.map = _line_map()
        self.profile = load_profile("default")
        self.search = SimpleNamespace(pose=None, correspondences=None)
        self.profiler = None
        self.governor = None
        self.poses = poses
        self.calls = []

    # What the Tracker composes a frame of (front, reprior, search_places, finish): one call is
    # recorded per place search, with the prior frames it was given (None: the network's).
    def front(self, frame, camera, prior_frames=None, deadline=None, setting=None, tracking=False, reduced=False):
        return self._front(frame, prior_frames)

    def reprior(self, front, prior_frames=None):
        return self._front(front.frame, prior_frames)

    def _front(self, frame, prior_frames):
        prior = np.asarray(prior_frames if prior_frames is not None else [0, 1], np.int32)
        budget = SimpleNamespace(relocalization_fits=lambda points, keypoints, reextract=False: True)
        given = None if prior_frames is None else list(prior_frames)
        return SimpleNamespace(
            frame=frame, prior=prior, given=given, gray=np.full((4, 4), frame, np.uint8), budget=budget, places=[], features=[]
        )

    def search_places(self, front, guide=None):
        self.calls.append((front.frame, "tracking" if guide is not None else "retrieval", front.given))
        return SimpleNamespace(estimate=SimpleNamespace(world_from_camera=self.poses[front.frame], num_inliers=200), reason="")

    def enter_frame(self):  # the tracker's frame clock (Localizer.enter_frame): the script's totals stand
        pass

    def close_frame(self, result):
        return result

    def finish(self, front, outcome):
        pose = outcome.estimate.world_from_camera
        return Result(
            success=True,
            world_from_camera=pose,
            camera_from_world=invert_pose(pose),
            num_inliers=200,
            num_matches=300,
            places_found=1,
            places_tried=1,
            prior_frames=front.prior,
            timings={"total": 10.0},
            num_prior_frames=2,
            epsilon=3.0,
            inlier_point_ids=np.arange(40, 60),
        )

    def close(self):
        pass

    def localize(self, frame, camera, prior_frames=None, deadline=None, setting=None, guide=None):
        front = self.front(frame, camera, prior_frames, deadline, setting, tracking=guide is not None)
        return self.finish(front, self.search_places(front, guide))


def _config():
    return load_profile("default").replace(stream={"confirm": 3, "retrieval_every": 0}).stream


def _poses():
    return [_pose(2.0 + 0.1 * i) for i in range(4)]


def test_without_a_hint_the_stream_starts_from_retrieval():
    tracker = Tracker(Scripted(_poses()), _config())
    first = tracker.localize(0, CAMERA, stamp=0.0)
    assert first.prior_used == "retrieval" and first.consistent is False


def test_an_initial_pose_starts_tracking_on_the_first_frame():
    localizer = Scripted(_poses())
    tracker = Tracker(localizer, _config())
    tracker.set_initial_pose(_pose(2.05))
    results = [tracker.localize(i, CAMERA, stamp=0.1 * i) for i in range(3)]
    assert [r.prior_used for r in results] == ["tracking"] * 3
    assert [r.consistent for r in results] == [True, True, True] and results[0].tracking_state == "tracking"
    assert all(path == "tracking" for _, path, _ in localizer.calls)  # the network never ran
    assert 2 in localizer.calls[0][2]  # the keyframe nearest to the hint is in the first frame's prior


def test_a_hint_far_from_the_frame_falls_back_to_retrieval():
    localizer = Scripted(_poses())
    tracker = Tracker(localizer, _config())
    tracker.set_initial_pose(_pose(300.0))  # 300 m off: more than stream.max_speed allows in 0.2 s
    first = tracker.localize(0, CAMERA, stamp=0.0)
    assert (0, "retrieval", None) in localizer.calls and first.prior_used == "retrieval" and first.consistent is False
    with pytest.raises(ValueError):
        tracker.set_initial_pose(np.eye(3))


def test_a_hint_on_the_odometry_input_starts_tracking():
    track = OdometryTrack()
    localizer = Scripted(_poses())
    tracker = Tracker(localizer, _config(), odometry=track)
    tracker.localize(0, CAMERA, stamp=0.0)  # no hint yet: retrieval
    assert localizer.calls[-1][1] == "retrieval"
    message = {"schema": "hierloc-pose-hint", "version": 1, "stamp": 0.05, "translation": [2.1, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]}
    kind, stamp, pose = parse_message(json.dumps(message).encode())
    assert kind == "pose_hint" and stamp == 0.05 and np.allclose(pose, _pose(2.1))
    track.set_pose_hint(stamp, pose)
    result = tracker.localize(1, CAMERA, stamp=0.1)
    assert result.prior_used == "tracking" and result.consistent is True
    assert track.take_pose_hint() is None  # taken once
    odometry = {"schema": "hierloc-odometry", "version": 1, "stamp": 1.0, "translation": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]}
    assert parse_message(json.dumps(odometry).encode())[0] == "odometry"


def test_initial_pose_argument():
    assert np.allclose(parse_initial_pose("1 2 3 1 0 0 0"), pose_matrix(np.eye(3), [1, 2, 3]))
    turned = parse_initial_pose("0,0,0, 0.7071068, 0, 0, 0.7071068")  # 90 degrees about z
    assert np.allclose(turned[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    assert np.allclose(parse_initial_pose(" ".join(str(v) for v in _pose(4.0).ravel())), _pose(4.0))
    for bad in ("1 2 3", "1 2 3 0 0 0 0", "a b c d e f g", " ".join(["2"] * 16), "nan 0 0 1 0 0 0"):
        with pytest.raises(ValueError, match="--initial-pose"):
            parse_initial_pose(bad)


def test_serve_refuses_a_bad_initial_pose_before_loading(run_hierloc, tmp_path):
    status, _, err = run_hierloc(
        "serve", "--map", tmp_path / "none", "--camera", "PINHOLE 640 480 500 500 320 240", "--source", tmp_path,
        "--output", "stdout", "--initial-pose", "1 2 3",
    )  # fmt: skip
    assert status != 0 and "--initial-pose" in err and "7" in err
