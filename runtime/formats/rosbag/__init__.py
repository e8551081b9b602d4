"""ROS bags without ROS (issue 20): images, intrinsics and poses from a ROS 1 ``.bag`` or a ROS 2 bag
(SQLite ``.db3`` or ``.mcap``), read with ``rosbags`` (the ``[ros]`` extra), streamed: a bag is never
loaded whole, and memory does not grow with its length (only the poses, a few numbers each, are kept).

* **images**: ``sensor_msgs/Image`` (``mono8``, ``bgr8``, ``rgb8``, ``bgra8``, ``rgba8``; ``mono16`` only
  when it converts to 8 bits exactly) and ``sensor_msgs/CompressedImage`` (JPEG, PNG). A ``mono8``
  image is a view of the message's buffer (no copy). Its time is the header stamp.
* **intrinsics**: ``sensor_msgs/CameraInfo`` (``--camera-info-topic``; by default the ``camera_info``
  beside the image topic: ``/cam/image_raw`` and ``/cam/image_raw/compressed`` -> ``/cam/camera_info``).
  Distortion ``plumb_bob``, ``rational_polynomial`` and ``equidistant`` is removed from each image
  with OpenCV maps computed once per camera (:class:`Undistorter`); the undistorted image's camera is
  ``P``'s left 3x3 (what ROS' ``image_proc`` publishes as ``image_rect``) when ``R`` is the identity,
  else ``K``. ROS puts the centre of the top-left pixel at 0 (OpenCV), hierloc at 0.5 (COLMAP): the
  principal point gains 0.5 here, once.
* **poses**: ``tf:PARENT:CHILD`` looks PARENT <- CHILD up through ``/tf`` and ``/tf_static`` (chains of
  static and dynamic transforms; ``PARENT_from_CHILD`` is the camera's ``world_from_camera`` when CHILD
  is the camera's optical frame, x right, y down, z forward); ``topic:/odom`` reads
  ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or ``PoseWithCovarianceStamped`` (the body's
  pose; ``extrinsics`` is ``body_from_camera``). Each dynamic transform is interpolated at the image
  stamp (linear in translation, slerp in rotation) between two samples no more than ``max_pose_gap``
  seconds apart; an image outside is skipped and counted (``BagFrames.stats``).

Errors are :class:`BagError` (a ``ValueError``: the command line prints one line, no traceback): a topic
that is not there (the image topics that are are listed), a bag that was cut short or is still being
written (what is complete is read, and the message says where it stopped; :mod:`hierloc.formats.bagscan`),
no camera_info and no ``--camera``, tf frames that never connect (the frames seen are named), image
stamps going backwards, an image whose size disagrees with its camera_info.
"""

from ..bagscan import BagError
from ..posetrack import (
    DEFAULT_MAX_POSE_GAP_S,
    MAX_POSE_GAP_S,
    PoseTrack,
    _slerp,  # noqa: F401 (the tests check the interpolation)
)
from .bag import (
    CAMERA_INFO_TYPE,
    IMAGE_TYPES,
    POSE_TYPES,
    TF_TYPE,
    Bag,
    Message,
    bag_kind,
    frame_name,
    require_rosbags,
    ros1_typestore,
    stamp_ns,
    typestore,
)
from .camera_info import (
    DISTORTION_MODELS,
    MAX_DISTORTION_COEFFICIENT,
    MIN_UNDISTORTED_COVERAGE,
    Undistorter,
    default_camera_info_topic,
    info_matrices,
    undistorter_from_camera_info,
)
from .frames import BagFrame, BagFrames
from .images import SUPPORTED_ENCODINGS, compressed_image_gray, image_gray, raw_image_gray
from .poses import PoseSource, PoseSpec, TfTree, parse_extrinsics

__all__ = [
    "Bag",
    "BagError",
    "BagFrame",
    "BagFrames",
    "CAMERA_INFO_TYPE",
    "DEFAULT_MAX_POSE_GAP_S",
    "DISTORTION_MODELS",
    "IMAGE_TYPES",
    "MAX_DISTORTION_COEFFICIENT",
    "MAX_POSE_GAP_S",
    "MIN_UNDISTORTED_COVERAGE",
    "Message",
    "POSE_TYPES",
    "PoseSource",
    "PoseSpec",
    "PoseTrack",
    "SUPPORTED_ENCODINGS",
    "TF_TYPE",
    "TfTree",
    "Undistorter",
    "bag_kind",
    "compressed_image_gray",
    "default_camera_info_topic",
    "frame_name",
    "image_gray",
    "info_matrices",
    "parse_extrinsics",
    "raw_image_gray",
    "require_rosbags",
    "ros1_typestore",
    "stamp_ns",
    "typestore",
    "undistorter_from_camera_info",
]
