"""hierloc map update (issue 29): a second session without poses, localized in the map and added."""

from __future__ import annotations

import hashlib
import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from hierloc.geometry import Camera

CAMERA = "PINHOLE 640 480 1520.4 1525.9 302.82 247.37"  # templering's


@pytest.fixture(scope="module")
def updated(dataset, templering_map, tmp_path_factory):
    """templering's map (its 23 even views) updated with 6 of its queries (odd views, poses
    withheld) and one frame of noise, which cannot be localized. Views around an object, not a
    camera's stream (its ground truth rolls by up to 170 degrees between views): --no-stream."""
    from hierloc.cli.main import main

    root = dataset("templering")
    folder = tmp_path_factory.mktemp("session2")
    names = [line.split()[0] for line in (root / "queries_with_intrinsics.txt").read_text().splitlines() if line.strip()][2:8]
    for name in names:
        (folder / name).symlink_to(root / "images" / name)
    noise = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)
    cv2.imwrite(str(folder / "zz_noise.png"), noise)
    out = folder.parent / "updated"
    args = ["-q", "map", "update", str(templering_map), "--images", str(folder), "--camera", CAMERA, "--out", str(out)]
    from hierloc.features.sift import SiftExtractor

    extracted: list[bytes] = []  # every local-feature extraction of the update: the image's bytes
    original = SiftExtractor.__call__

    def counted(self, image, *args, **kwargs):
        extracted.append(hashlib.sha1(np.ascontiguousarray(image)).digest())
        return original(self, image, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(SiftExtractor, "__call__", counted)
        assert main([*args, "--prior", "all", "--no-stream", "--workers", "1", "--executor", "local"]) == 0
    UPDATE_EXTRACTIONS[:] = extracted
    return root, names, out


UPDATE_EXTRACTIONS: list[bytes] = []


def test_update_extracts_each_new_frame_once(updated):
    """The session's features tasks (before the localization, on the executors) are both what the
    localization reads and the new keyframes' files: each frame's image goes through the extractor
    once, the one that cannot be localized included (any other call is the localizer's warm-up on an
    image of its own; --workers 1 runs the features tasks in this process, where they are counted)."""
    from hierloc.images import read_image

    root, names, out = updated
    folder = next(out.parent.glob("session2*"))
    frames = {hashlib.sha1(read_image(folder / name)).digest(): name for name in [*names, "zz_noise.png"]}
    counts = {name: UPDATE_EXTRACTIONS.count(digest) for digest, name in frames.items()}
    assert counts == {name: 1 for name in frames.values()}
    stats = json.loads((out / "manifest.json").read_text())["metadata"]["sessions"][-1]["stats"]
    assert stats["features_extracted"] == stats["session_features_extracted"] == stats["features_read"] == len(frames)
    assert stats["features_from_localization"] == 0 and stats["tasks_features"] == stats["tasks_features_reused"]  # no second file


def test_update_adds_the_session_near_its_true_poses(updated, templering_map):
    from hierloc.formats.queries import load_queries_gt
    from hierloc.geometry import pose_error
    from hierloc.map import Map

    root, names, out = updated
    before, after = Map.load(templering_map), Map.load(out)
    truth = load_queries_gt(root / "queries_gt.txt")
    added = after.keyframe_names[before.num_keyframes :]
    assert len(added) == len(names) and set(added) <= set(names)
    errors = [pose_error(after.keyframe_world_from_camera[before.num_keyframes + i], truth[n])[0] for i, n in enumerate(added)]
    assert np.median(errors) < 0.002 and max(errors) < 0.01  # templering: a ~0.1 m object, localized to ~2 mm
    assert after.num_points > before.num_points
    # the new keyframes observe existing points (tracks extended) and new ones
    new_obs = after.keyframe_obs_point[after.keyframe_obs_indptr[before.num_keyframes] :]
    assert (new_obs < before.num_points).sum() > 100 and (new_obs >= before.num_points).any()


def test_update_keeps_old_arrays_and_records_the_session(updated, templering_map):
    from hierloc.map import Map

    _, names, out = updated
    before, after = Map.load(templering_map), Map.load(out)
    K, P, num_obs = before.num_keyframes, before.num_points, before.num_observations
    for name in ("keyframe_camera", "keyframe_world_from_camera", "points_xyz", "points_descriptor"):
        assert np.array_equal(np.asarray(before.arrays[name]), np.asarray(after.arrays[name])[: len(before.arrays[name])]), name
    # no map images given: the old keyframes saw nothing new, their observation rows are the same
    assert np.array_equal(after.keyframe_obs_indptr[: K + 1], before.keyframe_obs_indptr)
    for name in ("keyframe_obs_point", "keyframe_obs_xy", "keyframe_obs_descriptor"):
        assert np.array_equal(np.asarray(after.arrays[name])[:num_obs], np.asarray(before.arrays[name])), name
    # every old point keeps its old observations (first, in the same order)
    lengths = np.diff(before.point_obs_indptr)
    firsts = after.point_obs_indptr[:P]
    taken = np.repeat(firsts, lengths) + np.arange(num_obs) - np.repeat(before.point_obs_indptr[:P], lengths)
    assert np.array_equal(after.point_obs_keyframe[taken], before.point_obs_keyframe)
    session = json.loads((out / "manifest.json").read_text())["metadata"]["sessions"][-1]
    assert session["frames"] == len(names) + 1 and session["added"] == after.num_keyframes - K
    assert session["not_localized"] == ["zz_noise.png"]  # listed, never guessed
    assert "zz_noise.png" not in after.keyframe_names
    decisions = dict(zip(session["frame"]["name"], session["frame"]["decision"]))
    assert decisions["zz_noise.png"] == "not localized"


def test_update_refuses_bad_input(run_hierloc, templering_map, tmp_path):
    status, _, err = run_hierloc("map", "update", templering_map, "--images", tmp_path, "--out", templering_map, "--camera", CAMERA)
    assert status != 0 and "the map itself" in err
    status, _, err = run_hierloc("map", "update", templering_map, "--images", tmp_path, "--out", tmp_path / "o", "--camera", CAMERA)
    assert status != 0 and "no images" in err
    status, _, err = run_hierloc("map", "update", templering_map, "--images", tmp_path, "--out", tmp_path / "o")
    assert status != 0 and "--camera" in err
    for name in ("a.png", "b.png"):  # images of another size than --camera says: the refusal names the problem
        cv2.imwrite(str(tmp_path / name), np.zeros((48, 64), np.uint8))
    # a prior that cannot run on the map (no global descriptors): refused before the session's features
    status, _, err = run_hierloc("map", "update", templering_map, "--images", tmp_path, "--out", tmp_path / "o", "--camera", CAMERA)
    assert status != 0 and "prior 'retrieval' cannot run on this map" in err and "features:" not in err
    status, _, err = run_hierloc(
        "map",
        "update",
        templering_map,
        "--images",
        tmp_path,
        "--out",
        tmp_path / "o",
        "--camera",
        CAMERA,
        "--prior",
        "all",
        "--workers",
        "1",
    )
    assert (
        status != 0
        and "no frame of" in err
        and f"bad image: 64x48, the camera says {CAMERA.split()[1]}x{CAMERA.split()[2]}: 2 frames" in err
    )
    assert not (tmp_path / "o").exists()


def test_common_reasons_counts_the_frames_not_localized():
    from hierloc.build.update import FrameOutcome, common_reasons

    outcomes = [
        FrameOutcome(i, f"{i}.png", None, 0.0, reason=r) for i, r in enumerate(["no valid pose", "bad image: x", "no valid pose", ""])
    ]
    outcomes.append(FrameOutcome(4, "4.png", None, 0.0, success=True))
    assert common_reasons(outcomes) == "no valid pose: 2 frames; bad image: x: 1 frame; no reason given: 1 frame"
    assert common_reasons(outcomes, top=1) == "no valid pose: 2 frames"
    assert common_reasons([]) == "" and common_reasons(outcomes[4:]) == ""


@pytest.mark.slow
def test_update_from_a_bag(dataset, templering_map, tmp_path, run_hierloc):
    """The same six views as a ROS 1 bag (mono8 + camera_info, 0.1 s apart): named by their stamps;
    with the map's images (--map-images), old keyframes are matched too and see new points."""
    pytest.importorskip("rosbags")
    from hierloc.formats.bagwriter import BagWriter
    from hierloc.formats.queries import load_queries_gt
    from hierloc.geometry import pose_error
    from hierloc.images import read_image
    from hierloc.map import Map

    root = dataset("templering")
    names = [line.split()[0] for line in (root / "queries_with_intrinsics.txt").read_text().splitlines() if line.strip()][2:8]
    camera = Camera.from_string(CAMERA)
    K = camera.K.copy()
    K[:2, 2] -= 0.5  # ROS pixels
    writer = BagWriter(tmp_path / "walk.bag", "ros1")
    for i, name in enumerate(names):
        stamp = 100 * 10**9 + i * 10**8
        writer.camera_info("/cam/camera_info", stamp, camera.width, camera.height, K)
        writer.image("/cam/image_raw", stamp, read_image(root / "images" / name), "mono8")
    writer.close()
    args = ["map", "update", templering_map, "--bag", tmp_path / "walk.bag", "--image-topic", "/cam/image_raw", "--out", tmp_path / "new"]
    status, _, err = run_hierloc(
        *args, "--bag-every", "0", "--no-stream", "--prior", "all", "--workers", "1", "--map-images", root / "images"
    )
    assert status == 0, err
    before, after = Map.load(templering_map), Map.load(tmp_path / "new")
    added = after.keyframe_names[before.num_keyframes :]
    assert added == [f"100.{100 * i:03d}.png" for i in range(len(names))]
    truth = load_queries_gt(root / "queries_gt.txt")
    errors = [pose_error(after.keyframe_world_from_camera[before.num_keyframes + i], truth[n])[0] for i, n in enumerate(names)]
    assert np.median(errors) < 0.002
    assert after.metadata["sessions"][-1]["source"].endswith("walk.bag:/cam/image_raw")
    assert after.metadata["sessions"][-1]["stats"]["old_keyframes_with_images"] > 0
    K, P = before.num_keyframes, before.num_points
    assert np.array_equal(np.asarray(after.points_xyz)[:P], np.asarray(before.points_xyz))
    assert np.array_equal(np.asarray(after.keyframe_world_from_camera)[:K], np.asarray(before.keyframe_world_from_camera))
    old_rows = after.keyframe_obs_point[: after.keyframe_obs_indptr[K]]
    assert len(old_rows) > before.num_observations and (old_rows >= P).any()  # old keyframes see new points


def test_a_session_added_twice_is_refused_before_any_work(updated, run_hierloc, tmp_path):
    _, names, out = updated
    folder = next(out.parent.glob("session2*"))  # the fixture's session folder
    status, _, err = run_hierloc("map", "update", out, "--images", folder, "--camera", CAMERA, "--out", tmp_path / "again")
    assert status != 0 and "added twice" in err and "--prefix" in err and not (tmp_path / "again").exists()


def _outcome(index, stamp, x, inliers=200, consistent=False):
    from hierloc.build.update import FrameOutcome

    pose = np.eye(4)
    pose[0, 3] = x
    name = f"{stamp:.3f}.png"
    return FrameOutcome(index, name, None, stamp, success=True, consistent=consistent, inliers=inliers, world_from_camera=pose)


def test_an_unconfirmed_pose_is_confirmed_only_by_the_motion_through_added_keyframes():
    """A pose the stream left unconfirmed counts when it continues the motion of the session's
    keyframes added before it (or after it, in reverse), near them in time; a jump does not."""
    from hierloc.build.update import confirm_by_keyframes
    from hierloc.config import load_profile

    stream = load_profile("default").stream  # confirm 3 x 0.2 s reach; 0.15 m deviation
    added = [_outcome(i, 0.1 * i, 0.1 * i, consistent=True) for i in range(4)]  # 1 m/s along x, 0.0-0.3 s
    follows, jumps, late, weak = _outcome(4, 0.4, 0.41), _outcome(5, 0.5, 1.5), _outcome(6, 1.5, 1.5), _outcome(7, 0.4, 0.4, inliers=20)
    before = _outcome(8, -0.1, -0.1)  # confirmed by the two after it, in reverse time
    confirm_by_keyframes([follows, jumps, late, weak, before], added, stream, min_inliers=50)
    assert follows.confident_pose and before.confident_pose
    assert not jumps.confident_pose and not late.confident_pose and not weak.confident_pose


def test_the_feature_cache_extracts_once_per_frame_and_setting():
    from hierloc.build.update import FeatureCache

    calls = []

    class Counting:
        kind = "sift"
        config = SimpleNamespace(contrast_threshold=0.02)  # the map's

        def __call__(self, image, camera=None, resize_max=None, max_keypoints=None, contrast_threshold=None):
            calls.append((resize_max, max_keypoints))
            return object()

    cache = FeatureCache(Counting(), (640, 2000))
    assert cache.kind == "sift"
    cache(None, resize_max=640, max_keypoints=2000)  # a warm-up (no frame): passed through, not kept
    cache.frame = "a.png"
    first = cache(None, resize_max=640, max_keypoints=2000)
    assert cache(None, resize_max=640, max_keypoints=2000) is first
    small = cache(None, resize_max=480, max_keypoints=2000)  # another setting: its own extraction, not the build's
    assert small is not first and cache.features == {"a.png": first}
    assert cache.extracted == 2 and len(calls) == 3
    # a stream asks for its contrast: the map's is the build's features, another is not
    assert cache(None, resize_max=640, max_keypoints=2000, contrast_threshold=0.02) is first and cache.extracted == 2
    other = cache(None, resize_max=640, max_keypoints=2000, contrast_threshold=0.03)
    assert other is not first and cache.features == {"a.png": first} and cache.extracted == 3


@pytest.mark.slow
def test_update_grows_onto_new_ground_in_rounds(dataset, monkeypatch):
    """kitti07: a map of 8 frames (known poses) and the next 10 frames of the drive without poses: the
    first ones overlap the map, the last ones only the frames added before them, so rounds are needed;
    the added keyframes near their known poses, each frame extracted once, the old points unchanged."""
    import hierloc.build.update as update
    from hierloc.build.builder import build_map
    from hierloc.build.update import update_map

    profiles = []
    localize_session = update.localize_session
    monkeypatch.setattr(update, "localize_session", lambda m, p, *a, **k: profiles.append(p) or localize_session(m, p, *a, **k))
    from hierloc.config import load_profile
    from hierloc.formats.dataset import dataset_queries
    from hierloc.geometry import pose_error

    map_images, images_dir, _, _ = dataset_queries(dataset("kitti07"))
    ordered = sorted(map_images, key=lambda image: image.name)
    first, second = ordered[:8], ordered[8:18]  # frames 0-14 and 16-34, every second frame (~1.6 m apart)
    profile = load_profile("default").replace(
        stream={"frame_interval_s": 0.2}, build={"keyframe_min_translation": 0.0, "keyframe_min_rotation_deg": 0.0}
    )
    base, _ = build_map(first, profile, workers=1, progress=False)
    grown, outcomes, stats = update_map(
        base, [(k.name, k.path) for k in second], second[0].camera, profile, "drive", workers=1, progress=False
    )
    truth = {k.name: k.world_from_camera for k in second}
    added = grown.keyframe_names[base.num_keyframes :]
    assert len(added) >= 5 and stats["rounds"] >= 2
    # every round localizes without the re-rank (at the map's frontier it ordered the new keyframes first)
    assert len(profiles) == stats["rounds"] and all(p.retrieval.rerank == "none" for p in profiles)
    assert profile.retrieval.rerank == "pose"  # the caller's profile unchanged
    rounds = grown.metadata["sessions"][-1]["frame"]["round"]
    assert max(rounds) >= 2  # some frame was added only once the map had grown toward it
    errors = []
    for k, name in enumerate(added):
        position, rotation = pose_error(grown.keyframe_world_from_camera[base.num_keyframes + k], truth[name])
        errors.append(position)
        assert rotation < 1.0, (name, position, rotation)
    # beside the map: as any query; further on, the drift of a map grown onto new ground (no loop
    # closure, see hierloc.build.update; measured 0.01 -> 0.68 m over these frames), bounded here
    assert max(errors[:2]) < 0.05 and max(errors) < 0.75, errors
    assert stats["features_extracted"] == stats["session_features_extracted"] == len(second)
    # the new keyframes' files are the session's features tasks': an earlier round's keyframe, old in
    # the next round, is read from its file too, nothing extracted again
    assert stats["tasks_features"] == stats["tasks_features_reused"] and stats["features_from_localization"] == 0
    assert np.array_equal(np.asarray(grown.points_xyz)[: base.num_points], np.asarray(base.points_xyz))
    # the vocabulary carried: the same words, the old points' words kept, every new point given one
    assert np.array_equal(grown.match_words, base.match_words) and len(grown.points_word) == grown.num_points
    assert np.array_equal(np.asarray(grown.points_word)[: base.num_points], np.asarray(base.points_word))


class _GrowingMap:
    """A stand-in for a map in :func:`update_map`'s rounds: base keyframes 0-4, then the session's
    frames in the order added; every new keyframe shares a point with base keyframe 1 alone."""

    path = "fake-map"

    def __init__(self, session_frames=()):
        self.session_frames = list(session_frames)  # the session indices of the keyframes added
        self.num_keyframes = 5 + len(self.session_frames)
        self.keyframe_names = [f"base{k}" for k in range(5)] + [f"{i:03d}.png" for i in self.session_frames]
        self.metadata = {}
        # point k: base keyframe k's own (k < 5); point 5 + j: new keyframe 5 + j's, seen by base keyframe 1 too
        seen_by = [[k] for k in range(5)] + [[1, 5 + j] for j in range(len(self.session_frames))]
        self.arrays = {
            "point_obs_indptr": np.cumsum([0] + [len(s) for s in seen_by]),
            "point_obs_keyframe": np.array([k for s in seen_by for k in s], np.int32),
        }

    def has(self, name):
        return False

    def keyframe_points(self, k):
        return np.array([k])


def test_a_later_round_localizes_again_only_frames_near_what_was_added(monkeypatch):
    """30 frames: 0-4 overlap the map, each later one is localized once a keyframe within 2 frames of it
    is in the map (the session grows the map up to frame 12), 13-29 never. A frame is localized again
    only when a keyframe added since its last try is within --stop-after-failures frames of it (3), or
    shares points with a keyframe it was searched in (frame 25: base keyframe 1, which every new keyframe
    sees): frames 16-24 and 26-29 are localized once, in the first round; frame 25 in every round."""
    from hierloc.build import extend, update
    from hierloc.build.update import FrameOutcome
    from hierloc.config import load_profile

    calls: dict[int, int] = {}

    def fake_localize(grown, profile, todo, camera, progress, cache, stop, indices, min_inliers):
        outcomes = []
        for (name, path), i in zip(todo, indices):
            calls[i] = calls.get(i, 0) + 1
            near = i < 5 or any(abs(i - j) <= 2 for j in grown.session_frames)
            pose = np.eye(4)
            pose[0, 3] = 0.1 * i
            ok = near and i <= 12
            o = FrameOutcome(i, name, path, 0.1 * i, success=ok, consistent=ok, inliers=200 if ok else 0, world_from_camera=pose)
            o.reason = "" if ok else "no valid pose"
            o.extra["searched"] = np.array([1 if i == 25 else 3])
            outcomes.append(o)
        return outcomes

    def fake_extend(grown, chosen, *args):
        return _GrowingMap(grown.session_frames + [o.index for o in chosen])

    monkeypatch.setattr(update, "localize_session", fake_localize)
    monkeypatch.setattr(update, "_extend", fake_extend)
    monkeypatch.setattr(update, "_check_prior", lambda *args: None)  # a fake map: no prior to run
    monkeypatch.setattr(extend, "session_features", lambda *args: {})  # no images: nothing to extract
    profile = load_profile("default").replace(build={"keyframe_min_translation": 0.0, "keyframe_min_rotation_deg": 0.0})
    frames = [(f"{i:03d}.png", f"/nowhere/{i:03d}.png") for i in range(30)]
    camera = Camera.from_string(CAMERA)
    grown, outcomes, stats = update.update_map(
        _GrowingMap(), frames, camera, profile, "fake", workers=1, progress=False, stop_after_failures=3
    )
    assert sorted(grown.session_frames) == list(range(13))
    rounds = grown.metadata["sessions"][-1]["rounds"]
    assert [r["added"] for r in rounds[:-1]] == [5, 2, 2, 2, 2] and rounds[-1]["added"] == 0
    assert all(calls[i] == 1 for i in [*range(16, 25), *range(26, 30)]), calls  # nothing near them changed
    assert calls[25] == len(rounds)  # covisible with every round's new keyframes
    assert calls[13] >= 2 and calls[7] == 3  # tried again as the map reached them (7: rounds 1, 2, 3)
    assert rounds[1]["unchanged"] == 25 - 4  # round 2: of 25 pending, 5-7 (near frame 4) and 25 tried


def test_nearest_keypoints_are_the_full_distance_matrixs_without_building_it():
    from hierloc.build.extend import _nearest_keypoints

    keypoints = np.array([[10.0, 10.0], [10.0, 10.0], [10.3, 10.0], [50.0, 20.0]])  # 0 and 1 tie
    xy = np.array([[10.0, 10.0], [10.25, 10.0], [50.0, 20.6], [30.0, 30.0]])
    assert _nearest_keypoints(keypoints, xy, 0.5).tolist() == [0, 2, -1, -1]  # ties: the lowest index
    assert _nearest_keypoints(keypoints, xy, 0.01).tolist() == [0, -1, -1, -1]
    assert _nearest_keypoints(keypoints, np.zeros((0, 2)), 0.5).shape == (0,)
    assert _nearest_keypoints(np.zeros((0, 2)), xy, 0.5).tolist() == [-1] * 4

    def written_out(keypoints, xy, tolerance):  # the whole matrix, as it used to be computed
        d2 = ((xy[:, None, :] - keypoints[None, :, :]) ** 2).sum(-1)
        best = d2.argmin(axis=1)
        return np.where(d2[np.arange(len(xy)), best] <= tolerance**2, best, -1)

    rng = np.random.default_rng(3)
    for _ in range(50):
        keypoints = np.round(rng.random((int(rng.integers(1, 80)), 2)) * 20, 1)
        xy = keypoints[rng.integers(0, len(keypoints), 40)] + np.round(rng.normal(0, 0.3, (40, 2)), 2)
        for tolerance in (0.01, 0.5, 2.0):
            assert np.array_equal(_nearest_keypoints(keypoints, xy, tolerance), written_out(keypoints, xy, tolerance))
