"""The optical-flow tracking rung (issue 31, hierloc.stream.flow): the last consistent pose's inliers
tracked into the next image by pyramidal Lucas-Kanade (OpenCV), from the motion model's projection,
a forward-backward check, then PnP; a rung the governor picks only when the budget needs it."""

import dataclasses

import cv2
import numpy as np
import pytest
from helpers import Clock, device

from hierloc.config import ProfileError, StreamConfig, TrackingRung, load_device, load_profile
from hierloc.geometry import Camera
from hierloc.localize.governor import Governor
from hierloc.localize.localizer import Localizer
from hierloc.stream.flow import FlowTracker, FlowTracks
from hierloc.stream.tracking import Tracker


def textured(seed=0, size=(240, 320)) -> np.ndarray:
    """A smooth random texture (corners everywhere, no flat region)."""
    noise = np.random.default_rng(seed).uniform(0, 255, size).astype(np.float32)
    image = cv2.GaussianBlur(noise, (0, 0), 2.0)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def shifted(image, dx: int, dy: int) -> np.ndarray:
    """``image`` moved by whole pixels (what was at (x, y) is at (x + dx, y + dy))."""
    return np.roll(np.roll(image, dy, axis=0), dx, axis=1)


def grid_tracks(gray, spacing=24, margin=48, depth=2.0):
    """Tracks on a grid away from the border, their 3D points at ``depth`` in front of an identity
    camera (world = camera), and that camera."""
    height, width = gray.shape
    camera = Camera("PINHOLE", width, height, (200.0, 200.0, width / 2, height / 2))
    xs, ys = np.meshgrid(np.arange(margin, width - margin, spacing), np.arange(margin, height - margin, spacing))
    points = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)  # OpenCV pixels
    pixels = points + 0.5  # hierloc pixels
    K = camera.K
    rays = np.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(points))], 1)
    tracks = FlowTracks(gray, points, np.arange(100, 100 + len(points)), rays * depth)
    return tracks, camera


def moved_camera(dx: float, dy: float, depth=2.0, focal=200.0) -> np.ndarray:
    """camera_from_world of the identity camera moved so that points at ``depth`` move by (dx, dy) px."""
    T = np.eye(4)
    T[:3, 3] = [dx * depth / focal, dy * depth / focal, 0.0]
    return T


def test_flow_tracks_a_known_shift_exactly_and_keeps_each_tracks_point():
    first = textured()
    second = shifted(first, 3, -2)
    tracks, camera = grid_tracks(first)
    result = FlowTracker(StreamConfig()).track(tracks, second, camera)  # no prediction: starts where it was
    assert result.points_2d.shape == (len(tracks), 2) and result.tried == len(tracks)
    np.testing.assert_allclose(result.points_2d, tracks.points_2d + [3.5, -1.5], atol=0.05)  # hierloc pixels
    np.testing.assert_array_equal(result.point_ids, tracks.point_ids)
    np.testing.assert_array_equal(result.points_3d, tracks.points_3d)
    assert (result.errors < 0.05).all()


def test_the_motion_models_projection_is_where_a_track_starts():
    """A 30 px jump with no pyramid (one level): from the previous position Lucas-Kanade's window
    never reaches it; from the predicted pose's projection it lands on it."""
    first = textured(seed=1)
    second = shifted(first, 30, 0)
    tracks, camera = grid_tracks(first)
    flat = FlowTracker(dataclasses.replace(StreamConfig(), flow_levels=0))
    lost = flat.track(tracks, second, camera)
    assert len(lost.point_ids) < len(tracks) // 4
    predicted = flat.track(tracks, second, camera, moved_camera(30, 0))
    assert len(predicted.point_ids) == len(tracks)
    np.testing.assert_allclose(predicted.points_2d, tracks.points_2d + [30.5, 0.5], atol=0.05)
    start = flat.initial_positions(tracks, camera, moved_camera(30, 0))
    np.testing.assert_allclose(start, tracks.points_2d + [30, 0], atol=1e-3)
    # a point behind the predicted camera starts where it was
    behind = dataclasses.replace(tracks, points_3d=tracks.points_3d * [1, 1, -1])
    np.testing.assert_allclose(flat.initial_positions(behind, camera, moved_camera(30, 0)), tracks.points_2d)


def test_the_forward_backward_check_drops_a_track_that_slid_onto_something_else():
    first = textured(seed=2)
    second = shifted(first, 2, 1)
    tracks, camera = grid_tracks(first)
    k = len(tracks) // 2
    x, y = (tracks.points_2d[k] + [2, 1]).astype(int)
    # the patch under track k is replaced in the new image (an occlusion): its forward flow converges
    # somewhere, but the flow back from there does not return to where it started
    second[y - 12 : y + 13, x - 12 : x + 13] = textured(seed=3, size=(25, 25))
    loose = FlowTracker(dataclasses.replace(StreamConfig(), flow_max_error_px=100.0)).track(tracks, second, camera)
    strict = FlowTracker(StreamConfig()).track(tracks, second, camera)
    assert 100 + k in loose.point_ids  # without the check the slid track survives
    assert 100 + k not in strict.point_ids
    assert len(strict.point_ids) >= len(tracks) - 3  # the others stay


def test_no_tracks_or_another_image_size_give_an_empty_result():
    flow = FlowTracker(StreamConfig())
    gray = textured()
    camera = Camera("PINHOLE", 320, 240, (200.0, 200.0, 160.0, 120.0))
    assert flow.keep(gray, camera, camera, np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3))) is None
    assert flow.keep(gray, camera, camera, None, None, None) is None
    tracks, camera = grid_tracks(gray)
    empty = dataclasses.replace(tracks, points_2d=tracks.points_2d[:0], point_ids=tracks.point_ids[:0], points_3d=tracks.points_3d[:0])
    for result in (flow.track(empty, gray, camera), flow.track(tracks, cv2.resize(gray, (160, 120)), camera)):
        assert result.points_2d.shape == (0, 2) and len(result.point_ids) == 0 and len(result.errors) == 0
    # a working image at half size: its inliers move to the image's pixels
    half = camera.scaled(0.5)
    kept = flow.keep(gray, camera, half, np.array([[10.0, 20.0]]), np.array([7]), np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(kept.points_2d, [[19.5, 39.5]], atol=1e-4)


@pytest.fixture(scope="module")
def synthetic(build_synthetic_map):
    return build_synthetic_map()


def _tracker(map, **stream):
    config = {"retrieval_every": 0, "tracking": "flow", "confirm": 1, "min_inliers": 30, **stream}
    return Tracker(Localizer(map, load_profile("default").replace(localizer={"prior": "all"}, stream=config)))


def test_a_stream_flows_after_a_sift_pass_refreshes_every_flow_max_frames_and_never_flows_from_a_failure(synthetic):
    map, queries = synthetic
    image, camera, truth = queries[0]
    tracker = _tracker(map, flow_max_frames=2)
    tracker.set_initial_pose(truth, stamp=0.0)  # a hint has no 2D tracks: the first frame is a SIFT pass
    paths = []
    for i in range(1, 6):
        result = tracker.localize(image, camera, stamp=0.1 * i)
        assert result.success and result.prior_used == "tracking" and result.consistent, result.reason
        assert np.linalg.norm(result.world_from_camera[:3, 3] - truth[:3, 3]) < 0.05
        paths.append(result.path)
    assert paths == ["guided", "flow", "flow", "guided", "flow"]
    assert tracker.flow_frames == 3 and tracker.flow_tracks.flow_frames == 1
    # a flow frame's keypoints are the tracks that survived; the next frame follows its inliers only
    assert result.num_keypoints >= result.num_inliers == len(tracker.flow_tracks) >= 30
    # a frame that fails (nothing in it) leaves no tracks: the next frame cannot flow from it
    failed = tracker.localize(np.zeros_like(image), camera, stamp=0.6)
    assert not failed.success and tracker.flow_tracks is None
    after = tracker.localize(image, camera, stamp=0.7)
    assert after.path != "flow" and after.prior_used != "tracking"
    assert tracker.flow_tracks is None or tracker.flow_tracks.flow_frames == 0  # from this frame, not the failed one


def test_the_free_stream_keeps_no_tracks(synthetic):
    map, queries = synthetic
    image, camera, truth = queries[0]
    tracker = _tracker(map, tracking="features")
    tracker.set_initial_pose(truth, stamp=0.0)
    results = [tracker.localize(image, camera, stamp=0.1 * i) for i in range(1, 4)]
    assert [r.path for r in results] == ["guided"] * 3 and not tracker.flow_possible and tracker.flow_tracks is None


def rungs(flow_recall: float):
    """Three SIFT rungs and a flow rung (features_ms: the flow), calibrated p50s in ms."""
    return [
        TrackingRung(0, 0, 24.0, features_ms=40.0, matching_ms=5.0, pnp_ms=3.0, total_ms=50.0, recall=1.0, tracked_share=0.9),
        TrackingRung(0, 480, 24.0, features_ms=22.0, matching_ms=5.0, pnp_ms=3.0, total_ms=32.0, recall=0.98, tracked_share=0.9),
        TrackingRung(500, 320, 16.0, features_ms=9.0, matching_ms=2.0, pnp_ms=2.0, total_ms=15.0, recall=0.95, tracked_share=0.8),
        TrackingRung(
            0, 320, 16.0, features_ms=2.0, matching_ms=0.0, pnp_ms=1.5, total_ms=6.0, recall=flow_recall, tracked_share=0.9, kind="flow"
        ),
    ]


def _rung_kinds(g, clock, frames):
    kinds = []
    for _ in range(frames):
        g.begin_frame(tracking=True)
        rung = g.tracking_rung
        stages = {"features": rung.features_ms, "clustering": 0.5, "matching": rung.matching_ms, "pnp": rung.pnp_ms}
        total = sum(stages.values())
        clock.now += total / 1e3
        g.observe({**stages, "total": total})
        kinds.append((rung.kind, rung.resize_max))
    return kinds


def test_the_governor_runs_the_flow_rung_only_when_the_cheaper_cost_is_needed():
    table = dataclasses.replace(device(), tracking_rungs=rungs(flow_recall=0.9))
    profile = load_profile("default").replace(governor={"enabled": True, "frame_budget_ms": 100.0})
    clock = Clock()
    g = Governor(dataclasses.replace(profile, device=table), clock=clock)
    assert [r.kind for r in g.ladder.rungs] == ["features", "features", "features", "flow"]  # by recall
    assert g.ladder.stages[3].tolist() == [2.0, 0.0, 0.0, 1.5]  # a flow frame clusters nothing
    assert set(_rung_kinds(g, clock, 12)) <= {("features", 480), ("features", 0)}
    g.budget_ms = 20.0  # 90 %: 18 ms; 320 px's 13.5 fits
    assert _rung_kinds(g, clock, 3) == [("features", 320)] * 3
    g.budget_ms = 10.0  # 9 ms: only the flow rung (4 ms) fits
    assert _rung_kinds(g, clock, 3) == [("flow", 320)] * 3
    g.budget_ms = 20.0  # room again: back to SIFT after min_frames (hysteresis)
    assert _rung_kinds(g, clock, 12)[-1] == ("features", 320)
    # the profile's own rung kind: a profile that tracks with flow starts at the flow rung
    flow_profile = profile.replace(stream={"tracking": "flow", "resize_max": 320, "search_radius_px": 16.0})
    assert Governor(dataclasses.replace(flow_profile, device=table), clock=Clock()).ladder.rung.kind == "flow"


def test_a_rung_or_profile_with_an_unknown_kind_is_refused(tmp_path):
    from hierloc.tools.calibrate import write_device_file

    table = dataclasses.replace(device(), tracking_rungs=rungs(0.9))
    path = tmp_path / "board.yaml"
    write_device_file(path, table)
    assert [r.kind for r in load_device(path).tracking_rungs] == ["features"] * 3 + ["flow"]
    path.write_text(path.read_text().replace("kind: flow", "kind: lucas"))
    with pytest.raises(ProfileError, match=r"tracking_rungs\[3\]\.kind"):
        load_device(path)
    with pytest.raises(ProfileError, match="tracking"):
        load_profile("default").replace(stream={"tracking": "klt"})
    with pytest.raises(ProfileError, match="kind must be one of"):
        dataclasses.replace(table, tracking_rungs=[dataclasses.replace(rungs(0.9)[3], kind="klt")]).validate()


def test_calibrate_measures_a_flow_rung_over_its_tracked_frames(synthetic):
    from hierloc.tools.calibrate import tracking_rungs

    map, queries = synthetic
    image, camera, truth = queries[0]
    profile = load_profile("default").replace(localizer={"prior": "all"}, stream={"retrieval_every": 0, "min_inliers": 30})
    names = [f"{i:06d}.png" for i in range(8)]
    images = {n: image for n in names}  # one view held still: the stream tracks from its third frame
    gt = {n: truth for n in names}
    stream = [(n, camera) for n in names]
    (flow,) = tracking_rungs(map, profile, stream, images, gt, 0.05, rungs=((0, 0, 0.0, "flow"),))
    assert flow.kind == "flow" and flow.recall == 1.0 and flow.tracked_share > 0
    # most tracked frames flowed (no guided matching): the p50s are theirs
    assert flow.features_ms > 0 and flow.matching_ms == 0.0 and flow.pnp_ms > 0
