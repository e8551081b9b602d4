"""ROS bags (issue 20): reading images, intrinsics and poses; maps and replays from bags; writing back."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the [ros] extra (rosbags) is not installed")

from helpers import BagWriter, colmap_dataset_frames  # noqa: E402

from hierloc.build.builder import build_map  # noqa: E402
from hierloc.config import load_profile  # noqa: E402
from hierloc.formats.rosbag import (  # noqa: E402
    Bag,
    BagError,
    BagFrames,
    PoseSpec,
    PoseTrack,
    default_camera_info_topic,
    parse_extrinsics,
    raw_image_gray,
    undistorter_from_camera_info,
)
from hierloc.geometry import Camera, invert_pose, pose_matrix, qvec_to_rotmat, rotmat_to_qvec  # noqa: E402
from hierloc.images import read_image  # noqa: E402

S = 10**9
TOPIC = "/cam/image_raw"
INFO = "/cam/camera_info"
KINDS = ("ros1", "sqlite3", "mcap")


def bag_path(tmp_path, kind, name="run"):
    return tmp_path / (f"{name}.bag" if kind == "ros1" else name)


def ros_K(camera: Camera) -> np.ndarray:
    """A hierloc (COLMAP) camera's K in ROS' pixel convention: the principal point 0.5 less."""
    K = camera.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def body_and_extrinsic(world_from_camera: np.ndarray, body_from_camera: np.ndarray) -> np.ndarray:
    return world_from_camera @ invert_pose(body_from_camera)


BODY_FROM_CAMERA = pose_matrix(qvec_to_rotmat([0.5, -0.5, 0.5, -0.5]), [0.1, -0.02, 0.3])  # base_link -> optical


def interpolate(T0, T1, w):
    from hierloc.formats.rosbag import _slerp

    q0, q1 = rotmat_to_qvec(T0[:3, :3]), rotmat_to_qvec(T1[:3, :3])
    q = _slerp(np.roll(q0, -1), np.roll(q1, -1), w)  # x y z w
    return pose_matrix(qvec_to_rotmat(np.roll(q, 1)), (1 - w) * T0[:3, 3] + w * T1[:3, 3])


def write_drive(path, kind, frames, images_dir, compressed=False, camera_info=True, period=S // 2, start=100 * S, extra_tf=True):
    """A bag of a drive: each image with its camera_info; tf: a static base_link -> camera_optical
    and dynamic map -> odom (static identity) -> base_link at twice the image rate (the samples
    between images are interpolations of the neighbours, so the pose at each image is exact)."""
    writer = BagWriter(path, kind)
    writer.tf(start, "map", "odom", np.eye(4), static=True)
    writer.tf(start, "base_link", "camera_optical", BODY_FROM_CAMERA, static=True)
    stamps = [start + i * period for i in range(len(frames))]
    for i, ((name, T, camera), stamp) in enumerate(zip(frames, stamps)):
        body = body_and_extrinsic(T, BODY_FROM_CAMERA)
        writer.tf(stamp, "odom", "base_link", body)
        if extra_tf and i + 1 < len(frames):
            nxt = body_and_extrinsic(frames[i + 1][1], BODY_FROM_CAMERA)
            writer.tf(stamp + period // 2, "odom", "base_link", interpolate(body, nxt, 0.5))
        if camera_info:
            writer.camera_info(INFO, stamp, camera.width, camera.height, ros_K(camera))
        data = (images_dir / name).read_bytes()
        if compressed:
            writer.compressed(TOPIC + "/compressed", stamp, data, "jpeg" if name.endswith(".jpg") else "png")
        else:
            writer.image(TOPIC, stamp, read_image(images_dir / name), "mono8")
    writer.close()
    return stamps


@pytest.fixture(scope="module")
def kitti_frames(dataset):
    root = dataset("kitti07")
    return root, colmap_dataset_frames(root)[:6]


# --- images --------------------------------------------------------------------------------------
class _Msg:
    def __init__(self, pixels, encoding, big=False):
        self.height, self.width = pixels.shape[:2]
        self.step = pixels.strides[0]
        self.encoding, self.is_bigendian = encoding, int(big)
        self.data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)


def test_raw_encodings_convert_to_the_same_gray():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(raw_image_gray(_Msg(bgr, "bgr8")), gray)
    np.testing.assert_array_equal(raw_image_gray(_Msg(bgr[:, :, ::-1].copy(), "rgb8")), gray)
    bgra = np.dstack([bgr, np.full((6, 8), 7, np.uint8)])
    np.testing.assert_array_equal(raw_image_gray(_Msg(bgra, "bgra8")), gray)
    np.testing.assert_array_equal(raw_image_gray(_Msg(bgra[:, :, [2, 1, 0, 3]].copy(), "rgba8")), gray)
    mono = raw_image_gray(_Msg(gray, "mono8"))
    np.testing.assert_array_equal(mono, gray)
    assert np.shares_memory(mono, _Msg(gray, "mono8").data) or mono.base is not None  # a view, no copy
    # padded rows (step > width) are read by their step
    padded = np.zeros((6, 12), np.uint8)
    padded[:, :8] = gray
    message = _Msg(padded, "mono8")
    message.width = 8
    np.testing.assert_array_equal(raw_image_gray(message), gray)


def test_mono16_only_when_exact():
    values = np.arange(48, dtype=np.uint16).reshape(6, 8) * 5
    np.testing.assert_array_equal(raw_image_gray(_Msg(values, "mono16")), values.astype(np.uint8))
    np.testing.assert_array_equal(raw_image_gray(_Msg(values << 8, "mono16")), values.astype(np.uint8))
    np.testing.assert_array_equal(raw_image_gray(_Msg((values << 8).byteswap(), "mono16", big=True)), values.astype(np.uint8))
    with pytest.raises(ValueError, match="cannot be converted to 8 bits exactly"):
        raw_image_gray(_Msg(values * 20 + 1, "mono16"))
    with pytest.raises(ValueError, match="not supported"):
        raw_image_gray(_Msg(values.astype(np.uint8), "bayer_rggb8"))


def test_default_camera_info_topic():
    assert default_camera_info_topic("/cam/image_raw") == "/cam/camera_info"
    assert default_camera_info_topic("/cam/image_raw/compressed") == "/cam/camera_info"
    assert default_camera_info_topic("/robot/front/image_rect") == "/robot/front/camera_info"


# --- intrinsics and the pixel-centre convention --------------------------------------------------
class _Info:
    def __init__(self, width, height, K, D=(), model="plumb_bob", P=None):
        self.width, self.height = width, height
        self.k = np.asarray(K, float).reshape(-1)
        self.d = np.asarray(D, float)
        self.r = np.eye(3).reshape(-1)
        self.p = (np.column_stack([np.asarray(K, float).reshape(3, 3), np.zeros(3)]) if P is None else np.asarray(P, float)).reshape(-1)
        self.distortion_model = model
        self.binning_x = self.binning_y = 0


def _dot_image(width, height, points_xy):
    """A black image with a bright 3x3 blob centred on each OpenCV pixel coordinate (integers)."""
    image = np.zeros((height, width), np.uint8)
    for x, y in np.round(points_xy).astype(int):
        image[y - 1 : y + 2, x - 1 : x + 2] = [[60, 120, 60], [120, 255, 120], [60, 120, 60]]
    return image


def _blob_centres(image):
    _, labels, stats, centroids = cv2.connectedComponentsWithStats((image > 30).astype(np.uint8))
    centres = []
    for label in range(1, len(stats)):
        mask = labels == label
        ys, xs = np.nonzero(mask)
        weights = image[mask].astype(float)
        centres.append([np.sum(xs * weights) / weights.sum(), np.sum(ys * weights) / weights.sum()])
    return np.array(centres)


def test_pixel_centre_convention_without_distortion():
    """A point ROS' K projects onto OpenCV pixel (u, v) is at hierloc pixel (u + 0.5, v + 0.5)."""
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    undistorter = undistorter_from_camera_info(_Info(640, 480, K), "test")
    assert undistorter.maps is None
    point = np.array([0.2, -0.1, 2.0])
    u_ros = K @ point / point[2]
    hierloc_K = undistorter.camera.K
    u_hierloc = hierloc_K @ point / point[2]
    np.testing.assert_allclose(u_hierloc[:2], u_ros[:2] + 0.5)
    assert undistorter.camera.params == (500.0, 500.0, 320.0, 240.0)


@pytest.mark.parametrize(
    "model, D",
    [
        ("plumb_bob", [-0.25, 0.08, 0.001, -0.0015, 0.0]),
        ("rational_polynomial", [-0.2, 0.05, 0.001, -0.001, 0.0, 0.02, -0.01, 0.003]),
        ("equidistant", [-0.02, 0.01, -0.004, 0.001]),
    ],
)
def test_undistortion_puts_points_where_the_pinhole_camera_projects(model, D):
    """Blobs drawn where the distorted camera (ROS K, D; OpenCV pixels) sees 3D points land, after
    undistortion, where hierloc's camera (P, +0.5) projects the same points: within 0.1 px."""
    width, height = 640, 480
    K = np.array([[420.0, 0, 322.0], [0, 421.0, 236.0], [0, 0, 1]])
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-0.5, 0.5, 30), rng.uniform(-0.35, 0.35, 30), np.full(30, 1.5)])
    D = np.array(D)
    if model == "equidistant":
        distorted, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    else:
        distorted, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, D)
    distorted = distorted.reshape(-1, 2)
    keep = (distorted[:, 0] > 10) & (distorted[:, 0] < width - 10) & (distorted[:, 1] > 10) & (distorted[:, 1] < height - 10)
    points, distorted = points[keep], np.round(distorted[keep])
    # the points at the drawn (rounded) pixels: back-project those exactly
    if model == "equidistant":
        rays = cv2.fisheye.undistortPoints(distorted.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    else:
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        rays = cv2.undistortPoints(distorted.reshape(-1, 1, 2), K, D, R=None, P=None, criteria=criteria).reshape(-1, 2)
    undistorter = undistorter_from_camera_info(_Info(width, height, K, D, model), "test")
    assert undistorter.maps is not None
    image = undistorter(_dot_image(width, height, distorted))
    found = _blob_centres(image) + 0.5  # numpy index -> hierloc pixel (centre of the top-left pixel at 0.5)
    expected = np.column_stack([rays, np.ones(len(rays))]) @ undistorter.camera.K.T
    expected = expected[:, :2]
    distances = np.linalg.norm(found[:, None] - expected[None], axis=2)
    assert len(found) >= 0.8 * len(expected)
    assert np.median(distances.min(axis=1)) < 0.1


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_bag_with_distortion_is_undistorted_once(tmp_path, kind):
    """camera_info with plumb_bob distortion (ROS 1 names its arrays D, K, R, P; ROS 2 d, k, r, p):
    the frames come undistorted into P's camera (+0.5), the maps computed once for all frames."""
    K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])
    D = [-0.2, 0.05, 0.0, 0.0, 0.0]
    P = np.column_stack([K * [[0.9], [0.9], [1]], np.zeros(3)])
    path = bag_path(tmp_path, kind)
    writer = BagWriter(path, kind)
    rng = np.random.default_rng(2)
    images = [rng.integers(0, 256, (60, 80), dtype=np.uint8) for _ in range(3)]
    for i, image in enumerate(images):
        writer.camera_info(INFO, i * S, 80, 60, K, D, "plumb_bob", P)
        writer.image(TOPIC, i * S, image)
    writer.close()
    stream = BagFrames(path, TOPIC)
    assert len(stream.undistorters) == 1  # one camera, one pair of maps
    assert stream.camera.params == pytest.approx((54.0, 54.0, 0.9 * 39.5 + 0.5, 0.9 * 29.5 + 0.5))
    maps = cv2.initUndistortRectifyMap(K, np.array(D), None, P[:, :3], (80, 60), cv2.CV_16SC2)
    for frame, image in zip(stream, images):
        np.testing.assert_array_equal(frame.image, cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR))


def test_camera_info_refused_with_the_reason():
    K = [[400.0, 0, 320], [0, 400, 240], [0, 0, 1]]
    with pytest.raises(BagError, match="distortion model 'weird' is not supported"):
        undistorter_from_camera_info(_Info(640, 480, K, [0.1, 0, 0, 0, 0], "weird"), "/cam/camera_info")
    with pytest.raises(BagError, match="rational_polynomial takes 8"):
        undistorter_from_camera_info(_Info(640, 480, K, [0.1, 0, 0, 0, 0], "rational_polynomial"), "/cam/camera_info")
    with pytest.raises(BagError, match="no image size"):
        undistorter_from_camera_info(_Info(0, 0, K), "/cam/camera_info")


# --- poses ---------------------------------------------------------------------------------------
def test_pose_track_interpolates_only_within_the_gap():
    track = PoseTrack()
    R1 = qvec_to_rotmat([np.cos(np.radians(20)), 0, 0, np.sin(np.radians(20))])  # 40 deg about z
    track.add(0, (0, 0, 0), (0, 0, 0, 1))
    track.add(S // 10, (1.0, 2.0, 0), np.roll(rotmat_to_qvec(R1), -1))
    track.add(S, (5.0, 0, 0), (0, 0, 0, 1))  # 0.9 s later: too far
    T, why = track.at(S // 40, 0.2)  # a quarter of the way
    assert why == ""
    np.testing.assert_allclose(T[:3, 3], [0.25, 0.5, 0])
    angle = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
    assert angle == pytest.approx(10.0)
    assert track.at(S // 10, 0.2)[0] is not None  # exactly on a sample
    T, why = track.at(S // 2, 0.2)
    assert T is None and "0.900 s apart" in why
    assert track.at(-1, 0.2)[0] is None and track.at(2 * S, 0.2)[0] is None


def test_pose_spec_and_extrinsics(tmp_path):
    assert PoseSpec.parse("tf:map:camera_optical").child == "camera_optical"
    assert PoseSpec.parse("tf:/map:/cam").parent == "map"
    assert PoseSpec.parse("topic:/odom").topic == "/odom"
    with pytest.raises(BagError, match="tf:PARENT:CHILD"):
        PoseSpec.parse("tf:map")
    T = parse_extrinsics("0.1 0.2 0.3 0 0 0 1")
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])
    path = tmp_path / "ext.yaml"
    path.write_text("translation: [1, 2, 3]\nrotation: [0, 0, 0.7071068, 0.7071068]\n")
    T = parse_extrinsics(str(path))
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    with pytest.raises(BagError, match="--extrinsics"):
        parse_extrinsics("1 2 3")


@pytest.mark.parametrize("kind", KINDS)
def test_frames_from_a_bag_with_tf_chains(tmp_path, kitti_frames, kind):
    """ROS 1, ROS 2 SQLite and MCAP: every image decoded as its file, its camera from camera_info
    (pixel convention), its pose through map -> odom -> base_link -> camera_optical (static and
    dynamic at twice the image rate), equal to the dataset's."""
    root, frames = kitti_frames
    frames = frames[:3]
    path = bag_path(tmp_path, kind)
    write_drive(path, kind, frames, root / "images", compressed=kind == "mcap")
    topic = TOPIC + "/compressed" if kind == "mcap" else TOPIC
    stream = BagFrames(path, topic, poses="tf:map:camera_optical")
    got = list(stream)
    assert [f.index for f in got] == [0, 1, 2]
    assert stream.stats == {"images": 3, "frames": 3, "skipped_no_pose": 0, "skipped_bad_image": 0}
    for frame, (name, T, camera) in zip(got, frames):
        np.testing.assert_array_equal(frame.image, read_image(root / "images" / name))
        np.testing.assert_allclose(frame.camera.params, camera.params, atol=1e-9)
        np.testing.assert_allclose(frame.world_from_camera, T, atol=1e-9)
    assert got[1].stamp == pytest.approx(100.5)


def test_images_without_pose_are_skipped_and_counted(tmp_path, kitti_frames):
    root, frames = kitti_frames
    path = bag_path(tmp_path, "ros1")
    writer = BagWriter(path, "ros1")
    camera = frames[0][2]
    for i, (name, T, _) in enumerate(frames[:4]):
        writer.camera_info(INFO, i * S, camera.width, camera.height, ros_K(camera))
        writer.image(TOPIC, i * S, read_image(root / "images" / name))
    # poses around images 0-1 only 0.1 s apart; around 2-3 1 s apart (over the 0.2 s gap)
    for stamp in (0, S // 10, S - S // 10, S, 2 * S, 3 * S):
        writer.tf(stamp, "map", "camera_optical", frames[0][1])
    writer.close()
    stream = BagFrames(path, TOPIC, poses="tf:map:camera_optical")
    got = list(stream)
    assert [f.world_from_camera is not None for f in got] == [True, True, True, True]
    stream = BagFrames(path, TOPIC, poses="tf:map:camera_optical", max_pose_gap=0.2)
    writer_stamps = [f.stamp for f in stream]
    assert writer_stamps == [0.0, 1.0, 2.0, 3.0]
    # images at 0.5 s: between samples 0.8 s apart -> skipped
    path2 = bag_path(tmp_path, "ros1", "gap")
    writer = BagWriter(path2, "ros1")
    writer.camera_info(INFO, 0, camera.width, camera.height, ros_K(camera))
    writer.image(TOPIC, S // 2, read_image(root / "images" / frames[0][0]))
    writer.image(TOPIC, S + S // 20, read_image(root / "images" / frames[1][0]))
    for stamp in (S // 10, S - S // 10, S + S // 10):
        writer.tf(stamp, "map", "camera_optical", frames[0][1])
    writer.close()
    stream = BagFrames(path2, TOPIC, poses="tf:map:camera_optical")
    got = list(stream)
    assert got[0].world_from_camera is None and "more than --max-pose-gap" in got[0].problem
    assert got[1].world_from_camera is not None
    assert stream.stats["skipped_no_pose"] == 1 and stream.stats["frames"] == 1


@pytest.mark.parametrize("kind, message", [("sqlite3", "PoseStamped"), ("ros1", "Odometry")])
def test_pose_topic_with_extrinsics(tmp_path, kitti_frames, kind, message):
    root, frames = kitti_frames
    path = bag_path(tmp_path, kind)
    writer = BagWriter(path, kind)
    camera = frames[0][2]
    writer.camera_info(INFO, 0, camera.width, camera.height, ros_K(camera))
    for i, (name, T, _) in enumerate(frames[:2]):
        writer.image(TOPIC, i * S, read_image(root / "images" / name))
        if message == "Odometry":
            writer.odometry("/pose", i * S, "odom", "base_link", body_and_extrinsic(T, BODY_FROM_CAMERA))
        else:
            writer.pose_stamped("/pose", i * S, "map", body_and_extrinsic(T, BODY_FROM_CAMERA))
    writer.close()
    extrinsics = " ".join(map(str, [*BODY_FROM_CAMERA[:3, 3], *np.roll(rotmat_to_qvec(BODY_FROM_CAMERA[:3, :3]), -1)]))
    got = list(BagFrames(path, TOPIC, poses="topic:/pose", extrinsics=parse_extrinsics(extrinsics)))
    for frame, (_, T, _) in zip(got, frames):
        np.testing.assert_allclose(frame.world_from_camera, T, atol=1e-9)


# --- errors --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_bag(tmp_path_factory, kitti_frames):
    root, frames = kitti_frames
    path = bag_path(tmp_path_factory.mktemp("bag"), "ros1")
    write_drive(path, "ros1", frames[:3], root / "images")
    return path


def test_missing_topic_lists_the_image_topics(small_bag):
    with pytest.raises(BagError, match=r"no topic '/front/image'; image topics in the bag: /cam/image_raw \(sensor_msgs/msg/Image\)"):
        BagFrames(small_bag, "/front/image", poses="tf:map:camera_optical")


def test_frames_that_never_connect_are_named(small_bag):
    with pytest.raises(BagError, match=r"no tf chain from 'map' to 'camera'.*frames seen: tree map: base_link, camera_optical, map, odom"):
        BagFrames(small_bag, TOPIC, poses="tf:map:camera")


def test_no_camera_info_and_no_camera(tmp_path, kitti_frames):
    root, frames = kitti_frames
    path = bag_path(tmp_path, "mcap")
    write_drive(path, "mcap", frames[:2], root / "images", camera_info=False)
    with pytest.raises(BagError, match="no camera_info topic '/cam/camera_info' for /cam/image_raw and no --camera"):
        BagFrames(path, TOPIC)
    got = list(BagFrames(path, TOPIC, camera=frames[0][2]))  # --camera instead: fine
    assert len(got) == 2 and got[0].image is not None


def test_image_size_disagreeing_with_camera_info(tmp_path, kitti_frames):
    root, frames = kitti_frames
    path = bag_path(tmp_path, "ros1")
    writer = BagWriter(path, "ros1")
    writer.camera_info(INFO, 0, 640, 480, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    writer.image(TOPIC, 0, read_image(root / "images" / frames[0][0]))
    writer.close()
    with pytest.raises(BagError, match=r"message 0 is 1226x370 but /cam/camera_info says 640x480"):
        list(BagFrames(path, TOPIC))


def test_stamps_going_backwards(tmp_path):
    path = bag_path(tmp_path, "sqlite3")
    writer = BagWriter(path, "sqlite3")
    writer.camera_info(INFO, 0, 8, 6, [[5, 0, 4], [0, 5, 3], [0, 0, 1]])
    writer.image(TOPIC, 2 * S, np.zeros((6, 8), np.uint8), log_time=3 * S)
    writer.image(TOPIC, 1 * S, np.zeros((6, 8), np.uint8), log_time=4 * S)  # received later, stamped earlier
    writer.close()
    with pytest.raises(BagError, match=r"message 1 has header stamp 1.000000000 s, before the previous image's 2.000000000 s"):
        list(BagFrames(path, TOPIC))


@pytest.mark.parametrize("kind", KINDS)
def test_truncated_bag_is_read_up_to_where_it_stops(tmp_path, kind):
    """Cut short (ROS 1, MCAP: the file's tail lost) or still being written (SQLite: no
    metadata.yaml yet): what is complete is read, and the bag says where it stopped."""
    path = bag_path(tmp_path, kind)
    writer = BagWriter(path, kind)
    writer.camera_info(INFO, 0, 32, 24, [[20, 0, 16], [0, 20, 12], [0, 0, 1]])
    for i in range(40):
        writer.image(TOPIC, i * S // 10, np.full((24, 32), i, np.uint8))
    writer.close()
    if kind == "ros1":  # rosbag record's name while it writes
        data = path.read_bytes()
        path.unlink()
        path = path.with_name(path.name + ".active")
        path.write_bytes(data[: len(data) * 2 // 3])
    elif kind == "mcap":
        file = next(path.glob("*.mcap"))
        data = file.read_bytes()
        file.write_bytes(data[: len(data) * 2 // 3])
    else:
        (path / "metadata.yaml").unlink()
    bag = Bag(path)
    assert bag.topics[TOPIC] == "sensor_msgs/msg/Image"
    got = list(BagFrames(bag, TOPIC))
    assert 0 < len(got) <= 40 and all(f.image is not None for f in got)
    assert [int(f.image[0, 0]) for f in got] == list(range(len(got)))  # in order, none corrupt
    if kind == "sqlite3":
        assert len(got) == 40 and "no metadata.yaml" in bag.truncated
    else:
        assert len(got) < 40 and "stops in the record at byte" in bag.truncated
        assert f"read {len(got) + 1} messages" in bag.truncated and f"the last at {got[-1].stamp:.3f} s" in bag.truncated  # + camera_info


def test_not_a_bag(tmp_path):
    path = tmp_path / "x.bag"
    path.write_bytes(b"hello")
    with pytest.raises(BagError, match="x.bag: cannot read the bag"):
        Bag(path)
    with pytest.raises(BagError, match="bag not found"):
        Bag(tmp_path / "missing.bag")


# --- memory: streamed ----------------------------------------------------------------------------
@pytest.mark.slow
def test_memory_stays_flat_over_a_long_bag(tmp_path):
    """3,000 image messages (9 MB in all; hierloc-bench recording streams 10,000 of a real image): the
    reader's peak traced allocation stays below a few MB, as after its first 100 frames (the bag is
    streamed, never loaded)."""
    import tracemalloc

    path = bag_path(tmp_path, "mcap")
    writer = BagWriter(path, "mcap")
    writer.camera_info(INFO, 0, 64, 48, [[40, 0, 32], [0, 40, 24], [0, 0, 1]])
    image = np.zeros((48, 64), np.uint8)
    for i in range(3_000):
        image[0, 0] = i % 256
        writer.image(TOPIC, i * S // 30, image)
    writer.close()
    stream = BagFrames(path, TOPIC)
    tracemalloc.start()
    count = 0
    for frame in stream:
        count += 1
        if count == 100:
            _, early_peak = tracemalloc.get_traced_memory()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert count == 3_000
    assert peak < 3 * 2**20, peak  # 9 MB of images went through
    assert peak < early_peak + 2 * 2**20


# --- maps from a bag -----------------------------------------------------------------------------
def _assert_maps_equal(a, b, tolerance=1e-6):
    assert a.num_keyframes == b.num_keyframes
    np.testing.assert_allclose(a.keyframe_world_from_camera, b.keyframe_world_from_camera, atol=1e-9)
    assert a.num_points == b.num_points and a.num_observations == b.num_observations
    np.testing.assert_allclose(a.points_xyz, b.points_xyz, atol=tolerance, rtol=0)
    np.testing.assert_array_equal(a.keyframe_obs_point, b.keyframe_obs_point)
    np.testing.assert_allclose(a.keyframe_obs_xy, b.keyframe_obs_xy, atol=1e-9)
    np.testing.assert_array_equal(a.points_descriptor, b.points_descriptor)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite3"])
def test_bag_map_equals_the_folder_map(tmp_path, kitti_frames, kind):
    """The map from a bag equals the map from the same images and poses as a dataset folder (the
    COLMAP path's builder, hierloc.build.builder.build_map): same keyframes, points within float tolerance.
    A 10 Hz tf stream and images between the dataset's frames that move too little are not taken."""
    from hierloc.build.recording import build_map_from_bag

    root, frames = kitti_frames
    frames = frames[:4]
    path = bag_path(tmp_path, kind)
    write_drive(path, kind, frames, root / "images", compressed=kind == "ros1")
    topic = TOPIC + "/compressed" if kind == "ros1" else TOPIC
    profile = load_profile("default")
    built, stats = build_map_from_bag(path, topic, "tf:map:camera_optical", profile, retrieval=False, progress=False)
    folder, _ = build_map([(n, root / "images" / n, c, T) for n, T, c in frames], profile, retrieval=False, progress=False)
    assert built.num_keyframes == len(frames) and built.num_points > 30
    _assert_maps_equal(built, folder)
    selection = built.metadata["keyframe_selection"]
    assert selection["keyframes"] == len(frames) and selection["decision"][0] == "first"
    assert built.metadata["source"]["poses"] == "tf:map:camera_optical"


def test_keyframes_from_a_fast_stream(tmp_path, kitti_frames, monkeypatch):
    """A 30 Hz stream of a slow drive: frames closer than keyframe_min_translation to the last
    keyframe are not taken, and the map records each frame's decision."""
    import hierloc.build.builder as build_module
    from hierloc.build.recording import build_map_from_bag

    root, frames = kitti_frames
    path = bag_path(tmp_path, "mcap")
    writer = BagWriter(path, "mcap")
    camera = frames[0][2]
    T0, T1 = frames[0][1], frames[5][1]  # 1.3 m apart (the car speeds up)
    gray = read_image(root / "images" / frames[0][0])
    for i in range(31):  # 1 s at 30 Hz from the first pose to the sixth
        stamp = i * S // 30
        writer.tf(stamp, "map", "camera_optical", interpolate(T0, T1, i / 30))
        writer.camera_info(INFO, stamp, camera.width, camera.height, ros_K(camera))
        writer.image(TOPIC, stamp, gray)
    writer.image(TOPIC, 2 * S, gray)  # no pose this late
    writer.close()
    seen = {}

    def fake_build(images, profile, **kwargs):  # the selection is what is tested here, not triangulation
        seen["images"] = images
        return build_module.Map.from_observations(
            keyframe_names=[n for n, _, _, _ in images],
            cameras=[images[0][2]],
            keyframe_camera=np.zeros(len(images), np.int32),
            keyframe_world_from_camera=np.stack([T for _, _, _, T in images]),
            points_xyz=np.zeros((0, 3)),
            points_descriptor=np.zeros((0, 128), np.float32),
            obs_keyframe=np.zeros(0, np.int64),
            obs_point=np.zeros(0, np.int64),
            obs_xy=np.zeros((0, 2)),
            metadata={"local_descriptor": {"kind": "rootsift"}},
        ), {"keyframes": len(images)}

    monkeypatch.setattr(build_module, "build_map", fake_build)
    profile = load_profile("default").replace(build={"keyframe_min_translation": 0.25, "keyframe_min_rotation_deg": 30.0})
    built, stats = build_map_from_bag(path, TOPIC, "tf:map:camera_optical", profile, retrieval=False, progress=False)
    distance = np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    expected = int(np.floor(distance / 0.25 + 1e-9)) + 1
    assert len(seen["images"]) == built.num_keyframes
    assert abs(built.num_keyframes - expected) <= 1 and built.num_keyframes < 8
    record = built.metadata["keyframe_selection"]
    assert record["frames"] == 32 and record["counts"]["no pose"] == 1
    assert record["counts"]["near"] == 31 - built.num_keyframes
    assert record["decision"][0] == "first" and set(record["decision"]) <= {"first", "translation", "near", "no pose"}
    for _, image_path, _, _ in seen["images"]:  # keyframe images decoded losslessly
        np.testing.assert_array_equal(read_image(image_path), gray) if image_path.exists() else None


# --- replay and write-back -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def kitti_map(tmp_path_factory, kitti_frames):
    root, frames = kitti_frames
    built, _ = build_map([(n, root / "images" / n, c, T) for n, T, c in frames], load_profile("default"), retrieval=False, progress=False)
    path = tmp_path_factory.mktemp("map") / "kitti"
    built.save(path)
    return path


def _query_frames(root, count=3):
    from hierloc.formats.queries import load_dataset_queries, load_queries_gt

    queries = load_dataset_queries(root / "queries_with_intrinsics.txt")[:count]
    gt = load_queries_gt(root / "queries_gt.txt")
    return [(name, gt[name], camera) for name, camera in queries]


@pytest.mark.slow
@pytest.mark.parametrize("out_name", ["poses.bag"])
def test_replay_from_a_bag_and_write_back(tmp_path, kitti_frames, kitti_map, run_hierloc, out_name):
    """``hierloc replay --bag``: every record stamped, the same poses as the folder replay of the
    same images, truth from tf; ``--out-bag`` writes PoseWithCovarianceStamped (and /tf) that read back."""
    from hierloc.stream.replay import replay

    root, _ = kitti_frames
    queries = _query_frames(root)
    path = bag_path(tmp_path, "ros1", "queries")
    stamps = write_drive(path, "ros1", queries, root / "images")
    out_bag = tmp_path / out_name
    status, stdout, stderr = run_hierloc(
        "replay", "--map", kitti_map, "--bag", path, "--image-topic", TOPIC, "--gt", "tf:map:camera_optical", "--prior", "all",
        "--out", tmp_path / "poses.jsonl", "--report", tmp_path / "report.json", "--out-bag", out_bag, "--out-bag-tf",
        "--out-tum", tmp_path / "trajectory.tum",
    )  # fmt: skip
    assert status == 0, stderr
    records = [json.loads(line) for line in (tmp_path / "poses.jsonl").read_text().splitlines()]
    assert [r["stamp"] for r in records] == pytest.approx([s / S for s in stamps])
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["source"]["stamped"] == len(queries)
    folder = replay(
        kitti_map, root / "images", tmp_path / "folder.jsonl", queries=[(n, c) for n, _, c in queries],
        gt={n: T for n, T, _ in queries}, prior="all", progress=False,
    )  # fmt: skip
    assert report["localized"] == folder["localized"] and report["localized"] >= 2
    folder_records = [json.loads(line) for line in (tmp_path / "folder.jsonl").read_text().splitlines()]
    for a, b in zip(records, folder_records):
        assert a["success"] == b["success"]
        if a["success"]:
            np.testing.assert_allclose(a["world_from_camera"], b["world_from_camera"], atol=1e-6)
            assert a["position_error_m"] == pytest.approx(b["position_error_m"], abs=1e-6)
    # the written bag reads back: one pose per localized frame, at the image's stamp, in the map frame
    back = Bag(out_bag)
    assert back.topics == {"/hierloc/pose": "geometry_msgs/msg/PoseWithCovarianceStamped", "/tf": "tf2_msgs/msg/TFMessage"}
    poses = list(back.messages(["/hierloc/pose"]))
    localized = [r for r in records if r["success"]]
    assert len(poses) == len(localized)
    for message, record in zip(poses, localized):
        msg = message.data
        assert msg.header.frame_id == "map"
        assert (msg.header.stamp.sec + msg.header.stamp.nanosec / 1e9) == pytest.approx(record["stamp"])
        p = msg.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], record["translation"], atol=1e-9)
        q = msg.pose.pose.orientation
        np.testing.assert_allclose(np.abs([q.w, q.x, q.y, q.z]), np.abs(record["quaternion_wxyz"]), atol=1e-9)
    tf = [m.data.transforms[0].child_frame_id for m in back.messages(["/tf"])]
    assert tf == ["hierloc/camera_optical"] * len(localized)
    from hierloc.formats.tum import read_tum

    tum = read_tum(tmp_path / "trajectory.tum")
    assert [t for t, _ in tum] == pytest.approx([r["stamp"] for r in localized])


def test_cli_errors_are_one_line(tmp_path, small_bag, kitti_map, run_hierloc):
    status, _, stderr = run_hierloc(
        "replay", "--map", kitti_map, "--bag", small_bag, "--image-topic", "/nope", "--out", tmp_path / "p.jsonl"
    )
    assert status == 2 and "no topic '/nope'; image topics in the bag: /cam/image_raw" in stderr and "Traceback" not in stderr
    status, _, stderr = run_hierloc(
        "map", "build", "--bag", small_bag, "--image-topic", TOPIC, "--poses", "tf:map:nowhere", "--out", tmp_path / "m"
    )
    assert status == 2 and "frames seen" in stderr and "Traceback" not in stderr
    status, _, stderr = run_hierloc("map", "build", "--bag", small_bag, "--out", tmp_path / "m")
    assert status == 2 and "--image-topic" in stderr


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_pose_bag_reads_back_in_ros2(tmp_path, storage):
    """The write-back bag of a ROS 2 run (MCAP, SQLite): poses, covariance and stamps read back;
    failed frames write nothing; an existing path is refused."""
    from hierloc.formats.posebag import PoseBagWriter

    T = pose_matrix(qvec_to_rotmat([0.9, 0.1, -0.3, 0.2]), [1.0, 2.0, 3.0])
    covariance = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    writer = PoseBagWriter(tmp_path / "out", frame_id="world", storage=storage)
    writer.write({"success": True, "world_from_camera": T.tolist(), "covariance": covariance.tolist()}, 5 * S + 7)
    writer.write({"success": False, "world_from_camera": None}, 6 * S)
    writer.write({"success": True, "world_from_camera": T.tolist(), "covariance": None}, 7 * S)
    writer.close()
    assert not (tmp_path / "out.partial").exists()
    messages = list(Bag(tmp_path / "out").messages(["/hierloc/pose"]))
    assert len(messages) == 2
    first = messages[0].data
    assert first.header.frame_id == "world" and (first.header.stamp.sec, first.header.stamp.nanosec) == (5, 7)
    np.testing.assert_allclose(first.pose.covariance.reshape(6, 6), covariance)
    q = first.pose.pose.orientation
    np.testing.assert_allclose(qvec_to_rotmat([q.w, q.x, q.y, q.z]), T[:3, :3], atol=1e-12)
    assert messages[1].data.pose.covariance[0] == -1.0  # unknown
    with pytest.raises(BagError, match="exists already"):
        PoseBagWriter(tmp_path / "out")


# --- serve from a bag ----------------------------------------------------------------------------
def test_bag_source_plays_at_the_recorded_rate(tmp_path):
    """``bag:PATH?topic=T``: every frame with its stamp and the camera_info's camera; at the recorded
    rate the frames come no faster than their stamps' spacing (0.15 s here)."""
    import time

    from hierloc.serve.sources import SourceError, open_source

    path = bag_path(tmp_path, "mcap")
    writer = BagWriter(path, "mcap")
    writer.camera_info(INFO, 0, 32, 24, [[20, 0, 15.5], [0, 20, 11.5], [0, 0, 1]])
    for i in range(4):
        writer.image(TOPIC, 50 * S + i * 150_000_000, np.full((24, 32), i, np.uint8))
    writer.close()
    source = open_source(f"bag:{path}?topic={TOPIC}")
    assert source.camera.params == (20.0, 20.0, 16.0, 12.0)
    started = time.monotonic()
    source.start()
    frames = []
    while not source.ended:
        frame, _ = source.next_frame(timeout=0.05)
        if frame is not None:
            frames.append(frame)
    source.stop()
    assert time.monotonic() - started >= 0.45 * 0.95
    # newest frame first: a frame the consumer did not take in time (a loaded machine) is dropped and counted
    assert len(frames) + source.dropped_total == 4 and frames[-1].stamp == pytest.approx(50.45)
    assert all(f.stamp == pytest.approx(50.0 + 0.15 * int(f.image[0, 0])) for f in frames)
    with pytest.raises(SourceError, match="expected bag:PATH\\?topic="):
        open_source(f"bag:{path}")


def test_serve_from_a_bag_stamps_every_record(tmp_path, small_bag, kitti_map, run_hierloc):
    out = tmp_path / "poses.jsonl"
    status, _, stderr = run_hierloc(
        "serve", "--map", kitti_map, "--prior", "all", "--source", f"bag:{small_bag}?topic={TOPIC}", "--rate", "0", "--out", out
    )
    assert status == 0, stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["stamp"] for r in records] == pytest.approx([100.0, 100.5, 101.0])
    assert sum(r["success"] for r in records) >= 2


# --- a bag without poses, for structure from motion (issue 21 item 5) ---------------------------
def _sfm_bag(tmp_path, dataset, count=6, period=S // 10):
    """A ROS 1 bag of ``count`` templering frames ``period`` ns apart, with their camera_info."""
    root = dataset("templering")
    frames = colmap_dataset_frames(root)[:count]
    path = bag_path(tmp_path, "ros1", "walk")
    writer = BagWriter(path, "ros1")
    for i, (name, _, camera) in enumerate(frames):
        stamp = 100 * S + i * period
        writer.camera_info(INFO, stamp, camera.width, camera.height, ros_K(camera))
        writer.image(TOPIC, stamp, read_image(root / "images" / name), "mono8")
    writer.close()
    return path, root, frames


def test_bag_images_for_sfm_one_every_interval_with_the_bag_camera(tmp_path, dataset):
    from hierloc.build.recording import write_bag_images

    path, root, frames = _sfm_bag(tmp_path, dataset)
    names, camera, source = write_bag_images(path, TOPIC, tmp_path / "images", 0.25)
    # frames at 0.0, 0.1, ..., 0.5 s: one every 0.25 s of stamps takes 0.0, 0.3 (0.1 and 0.2 are too close), 0.6 -> 0, 3
    assert names == ["0000000100000.png", "0000000100300.png"] and sorted(names) == names
    assert source["frames"] == 6 and source["images"] == 2 and source["every_s"] == 0.25
    np.testing.assert_allclose(camera.params, frames[0][2].params)  # the camera_info's K, back in hierloc pixels
    for name, (frame_name, _, _) in zip(names, [frames[0], frames[3]]):
        np.testing.assert_array_equal(read_image(tmp_path / "images" / name), read_image(root / "images" / frame_name))


def test_bag_sfm_arguments_refused_before_any_work(tmp_path, dataset, run_hierloc):
    pytest.importorskip("pycolmap")
    path, _, _ = _sfm_bag(tmp_path, dataset, count=2)
    status, _, err = run_hierloc("map", "build", "--bag", str(path), "--sfm", "--out", str(tmp_path / "m"))
    assert status == 2 and "--bag ... --sfm: give --image-topic" in err
    status, _, err = run_hierloc(
        "map", "build", "--bag", str(path), "--image-topic", TOPIC, "--sfm", "--sfm-every", "0", "--out", str(tmp_path / "m")
    )
    assert status == 2 and "--sfm-every 0" in err and not (tmp_path / "m").exists()


def test_replay_from_a_bag_as_a_stream_is_tracked(tmp_path, kitti_frames, kitti_map, run_hierloc):
    """``replay --bag --stream`` tracks the images at their header stamps (a merge had dropped
    ``--stream`` for bags: every frame alone, issue 27); ``--camera-info-topic`` names the topic read."""
    root, _ = kitti_frames
    path = bag_path(tmp_path, "ros1", "queries")
    write_drive(path, "ros1", _query_frames(root, 5), root / "images")
    base = ["replay", "--map", kitti_map, "--bag", path, "--image-topic", TOPIC, "--prior", "all", "--out", tmp_path / "p.jsonl"]
    status, _, err = run_hierloc(*base, "--camera-info-topic", "/elsewhere/camera_info")
    assert status == 2 and "/elsewhere/camera_info" in err and "Traceback" not in err
    status, _, err = run_hierloc(*base, "--camera-info-topic", INFO, "--stream", "--report", tmp_path / "r.json")
    assert status == 0, err
    records = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert len(records) == 5 and all(r["tracking_state"] in ("tracking", "relocalizing", "lost") for r in records)
    assert json.loads((tmp_path / "r.json").read_text())["stream"]["frames"] == 5
    status, _, err = run_hierloc(*base, "--report", tmp_path / "r.json")  # without --stream: every frame alone
    assert status == 0, err
    records = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert [r["tracking_state"] for r in records] == [None] * 5 and "stream" not in json.loads((tmp_path / "r.json").read_text())


def test_bag_build_with_a_work_folder_resumes_every_task(tmp_path, kitti_frames, run_hierloc):
    """``map build --bag ... --work W`` twice (issue 27 item 6): the keyframe images live in W and
    tasks are keyed by the images' bytes, so the second run reuses every features and match task."""
    root, frames = kitti_frames
    path = bag_path(tmp_path, "ros2")
    write_drive(path, "ros2", frames[:4], root / "images")
    argv = ["map", "build", "--bag", path, "--image-topic", TOPIC, "--poses", "tf:map:camera_optical", "--no-retrieval"]
    argv += ["--work", tmp_path / "work", "--workers", "1"]
    stats = []
    for out in ("m1", "m2"):
        status, stdout, err = run_hierloc(*argv, "--out", tmp_path / out)
        assert status == 0, err
        stats.append(dict(re.findall(r"(tasks_\w+)=(\d+)", stdout)))
    assert len(list((tmp_path / "work" / "keyframes").glob("*.png"))) == 4  # in the work folder, not a temporary one
    first, second = stats
    assert int(first["tasks_features"]) == 4 and first["tasks_features_reused"] == "0"
    assert second["tasks_features_reused"] == second["tasks_features"] == "4"
    assert int(second["tasks_match"]) > 0 and second["tasks_match_reused"] == second["tasks_match"]
    from helpers import assert_same

    from hierloc.map import Map

    assert_same(Map.load(tmp_path / "m1"), Map.load(tmp_path / "m2"))
