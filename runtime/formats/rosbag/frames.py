"""The frame stream of a bag (:class:`BagFrames`): images in stamp order with their camera
(fixed or from camera_info, undistorted) and pose, the skipped ones counted."""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np

from ...geometry import Camera
from ...images import DEFAULT_MAX_IMAGE_PIXELS
from ...log import get_logger
from ..bagscan import BagError
from ..posetrack import DEFAULT_MAX_POSE_GAP_S
from .bag import CAMERA_INFO_TYPE, IMAGE_TYPES, Bag, Message, stamp_ns
from .camera_info import Undistorter, default_camera_info_topic, info_matrices, undistorter_from_camera_info
from .images import image_gray
from .poses import PoseSource, PoseSpec

log = get_logger("rosbag")


# --- frames: images with their camera and pose ---------------------------------------------------
@dataclass
class BagFrame:
    index: int  # the message's position on the image topic (0, 1, ...)
    stamp_ns: int  # header stamp
    image: np.ndarray | None  # grayscale uint8, undistorted; None with ``problem``
    camera: Camera | None
    world_from_camera: np.ndarray | None = None  # None: no pose asked for, or none at the stamp (``problem``)
    problem: str = ""
    message: Message | None = None  # a lazy frame's message, until :meth:`BagFrames.decode`
    undistorter: Undistorter | None = None  # its camera_info's (None with a fixed --camera)

    @property
    def stamp(self) -> float:
        return self.stamp_ns / 1e9

    @property
    def name(self) -> str:
        """``SECONDS.NANOSECONDS.png``: the stamp, as TUM names images."""
        return f"{self.stamp_ns // 1_000_000_000}.{self.stamp_ns % 1_000_000_000:09d}.png"


class BagFrames:
    """The frames of one image topic, streamed (iterate once per pass). ``camera``: intrinsics for
    every image (``--camera``; OpenCV distortion then stays with the camera, as for image folders),
    else the camera_info topic's (undistorted here). ``poses``: a :class:`PoseSpec` (``None``: no
    poses). ``lazy``: frames come without their image, decoded by :meth:`decode` when wanted (map
    building decodes its keyframes only). ``stats`` counts the frames and why any was skipped."""

    def __init__(
        self,
        bag: Bag | str | os.PathLike,
        image_topic: str,
        camera_info_topic: str | None = None,
        camera: Camera | None = None,
        poses: PoseSpec | str | None = None,
        max_pose_gap: float = DEFAULT_MAX_POSE_GAP_S,
        extrinsics: np.ndarray | None = None,
        max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
        lazy: bool = False,
    ):
        self.lazy = lazy
        self.bag = bag if isinstance(bag, Bag) else Bag(bag)
        self.image_topic = image_topic
        self.image_type = self.bag.require_topic(image_topic, IMAGE_TYPES, "image")
        self.max_pixels = max_pixels
        self.fixed_camera = camera
        self.camera_info_topic = None
        self.undistorters: list[tuple[int, Undistorter]] = []  # (first stamp, undistorter), one per distinct camera_info seen
        if camera is None:
            topic = camera_info_topic or default_camera_info_topic(image_topic)
            if topic not in self.bag.topics:
                infos = sorted(t for t, kind in self.bag.topics.items() if kind == CAMERA_INFO_TYPE)
                raise BagError(
                    f"{self.bag.path}: no camera_info topic {topic!r} for {image_topic} and no --camera/--calibration: "
                    f"give --camera-info-topic (camera_info topics in the bag: {', '.join(infos) or 'none'}) or --camera"
                )
            self.bag.require_topic(topic, (CAMERA_INFO_TYPE,), "camera_info")
            self.camera_info_topic = topic
            self._read_camera_info()
        if isinstance(poses, str):
            poses = PoseSpec.parse(poses)
        self.poses = PoseSource(self.bag, poses, max_pose_gap, extrinsics) if poses is not None else None
        self.stats = {"images": 0, "frames": 0, "skipped_no_pose": 0, "skipped_bad_image": 0}

    def _undistorter(self, info) -> Undistorter:
        """The undistortion of a camera_info message, made once per distinct camera."""
        key = (int(info.width), int(info.height), str(info.distortion_model), *(m.tobytes() for m in info_matrices(info)))
        if key not in self._by_camera_info:
            self._by_camera_info[key] = undistorter_from_camera_info(info, f"{self.bag.path}: {self.camera_info_topic}")
            self.undistorters.append((stamp_ns(info.header), self._by_camera_info[key]))
            if len(self.undistorters) > 1:
                log.warning(
                    f"{self.bag.path}: {self.camera_info_topic}: the intrinsics change at {stamp_ns(info.header) / 1e9:.3f} s; "
                    "each image takes the latest camera_info before it"
                )
        return self._by_camera_info[key]

    def _read_camera_info(self) -> None:
        """The first camera_info (the frames' camera before any image): the rest come with the images."""
        self._by_camera_info: dict = {}
        for message in self.bag.messages([self.camera_info_topic]):
            self._first = self._undistorter(message.data)
            break
        else:
            raise BagError(f"{self.bag.path}: {self.camera_info_topic}: the topic has no message: give --camera or --calibration")

    @property
    def camera(self) -> Camera:
        """The frames' camera (the first camera_info's when it changes)."""
        return self.fixed_camera if self.fixed_camera is not None else self._first.camera

    def __iter__(self):
        """One pass over the image topic and its camera_info, in log order: each image takes the
        latest camera_info received before it (the first one for images before any)."""
        previous = None
        self.stats = {"images": 0, "frames": 0, "skipped_no_pose": 0, "skipped_bad_image": 0}
        current = self._first if self.fixed_camera is None else None
        topics = [self.image_topic] + ([self.camera_info_topic] if self.camera_info_topic else [])
        index = 0
        for message in self.bag.messages(topics):
            if message.topic != self.image_topic:
                current = self._undistorter(message.data)
                continue
            stamp = stamp_ns(message.data.header)
            if previous is not None and stamp == previous:
                raise BagError(
                    f"{self.bag.path}: {self.image_topic}: message {index} has the header stamp {stamp / 1e9:.9f} s of the image "
                    "before it (duplicate stamps: a frame recorded twice, or a driver that does not stamp); refused"
                )
            if previous is not None and stamp < previous:
                raise BagError(
                    f"{self.bag.path}: {self.image_topic}: message {index} has header stamp {stamp / 1e9:.9f} s, "
                    f"before the previous image's {previous / 1e9:.9f} s (stamps going backwards)"
                )
            previous = stamp
            self.stats["images"] += 1
            yield self._frame(index, stamp, message, current)
            index += 1

    def _frame(self, index: int, stamp: int, message: Message, undistorter: Undistorter | None) -> BagFrame:
        world_from_camera = None
        if self.poses is not None:
            world_from_camera, why = self.poses.world_from_camera(stamp)
            if world_from_camera is None:
                self.stats["skipped_no_pose"] += 1
                return BagFrame(index, stamp, None, None, None, f"no pose: {why}")
        camera = self.fixed_camera if undistorter is None else undistorter.camera
        frame = BagFrame(index, stamp, None, camera, world_from_camera, message=message, undistorter=undistorter)
        return frame if self.lazy else self.decode(frame)

    def decode(self, frame: BagFrame) -> BagFrame:
        """The frame's image, decoded and undistorted (``lazy`` frames: only those that are wanted)."""
        message, frame.message = frame.message, None
        if message is None:
            return frame
        problem = ""
        try:
            gray = image_gray(message.data, message.msgtype, self.max_pixels)
            size = (gray.shape[1], gray.shape[0])
            if self.fixed_camera is None:
                camera = frame.camera
                if size != (camera.width, camera.height):
                    raise BagError(
                        f"{self.bag.path}: {self.image_topic}: message {frame.index} is {size[0]}x{size[1]} "
                        f"but {self.camera_info_topic} says {camera.width}x{camera.height}"
                    )
                gray = frame.undistorter(gray)
            elif size != (frame.camera.width, frame.camera.height):
                problem = f"image is {size[0]}x{size[1]} but the camera says {frame.camera.width}x{frame.camera.height}"
        except BagError:
            raise
        except (ValueError, cv2.error) as error:
            problem = f"bad image: {error}"
        if problem:
            self.stats["skipped_bad_image"] += 1
            frame.problem = problem
            return frame
        self.stats["frames"] += 1
        frame.image = gray
        return frame
