"""Pose and camera conventions, stated once for all of hierloc.

Poses
-----
A pose is a 4x4 float64 rigid transform named ``<to>_from_<from>``:

* ``world_from_camera`` maps a point in camera coordinates to world coordinates,
  ``X_world = R @ X_camera + t``; its translation is the camera centre in the world.
* ``camera_from_world`` is its inverse. It is what COLMAP's ``images.txt`` (``qvec``,
  ``tvec``) and hloc's ``queries_gt.txt`` store, and what ``cv2.solvePnP`` returns.

Camera coordinates are OpenCV's and COLMAP's: x right, y down, z forward (looking direction).
Quaternions are Hamilton, scalar first ``(w, x, y, z)``, as in COLMAP.

Pixels
------
All 2D coordinates in hierloc (map observations, query keypoints, camera principal points)
follow COLMAP: the centre of the top-left pixel is (0.5, 0.5). OpenCV keypoints put it at
(0, 0), so :func:`opencv_to_pixel` adds 0.5 once, where keypoints are detected. With that,
``K`` from :attr:`Camera.K` projects straight to hierloc pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Camera models the map and the localizer understand (COLMAP names and parameter order).
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}

OPENCV_PIXEL_OFFSET = 0.5
MAX_CAMERA_SIDE = 1 << 16


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera, COLMAP model names and parameter order."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"unsupported camera model {str(self.model)[:40]!r}; supported: {sorted(CAMERA_MODELS)}")
        expected = len(CAMERA_MODELS[self.model])
        if len(self.params) != expected:
            raise ValueError(f"camera model {self.model} takes {expected} parameters, got {len(self.params)}")
        if not (0 < self.width <= MAX_CAMERA_SIDE and 0 < self.height <= MAX_CAMERA_SIDE):
            raise ValueError(f"camera size must be in 1..{MAX_CAMERA_SIDE} pixels a side, got {self.width}x{self.height}")
        if not all(np.isfinite(self.params)):
            raise ValueError(f"camera parameters must be finite, got {self.params}")
        focal = [p for n, p in zip(CAMERA_MODELS[self.model], self.params) if n in ("f", "fx", "fy")]
        if not all(f > 0 for f in focal):
            # A negative focal length mirrors the image: PnP then "succeeds" rotated by 180 degrees.
            raise ValueError(f"camera focal length must be > 0, got {self.model} {self.params}")
        names = dict(zip(CAMERA_MODELS[self.model], self.params))
        if not (0 < names["cx"] < self.width and 0 < names["cy"] < self.height):
            # A principal point outside the image is a typo (or another camera's intrinsics): PnP
            # still "succeeds", metres and degrees off (issue 23).
            raise ValueError(f"principal point ({names['cx']}, {names['cy']}) outside the {self.width}x{self.height} image")
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))

    @classmethod
    def from_string(cls, text: str) -> "Camera":
        """Parse ``"PINHOLE W H fx fy cx cy"`` (hloc's query list and COLMAP's cameras.txt)."""
        fields = text.split()
        if len(fields) < 3:
            raise ValueError(f"camera string {text[:120]!r}: expected 'MODEL W H PARAMS...'")
        try:
            return cls(fields[0], int(fields[1]), int(fields[2]), tuple(float(v) for v in fields[3:]))
        except ValueError as error:
            raise ValueError(f"camera string {text[:120]!r}: {error}") from None

    def to_string(self) -> str:
        return " ".join([self.model, str(self.width), str(self.height)] + [repr(p) for p in self.params])

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params)}

    @classmethod
    def from_dict(cls, data: dict) -> "Camera":
        return cls(str(data["model"]), int(data["width"]), int(data["height"]), tuple(data["params"]))

    @property
    def K(self) -> np.ndarray:
        names = CAMERA_MODELS[self.model]
        p = dict(zip(names, self.params))
        fx = p.get("fx", p.get("f"))
        fy = p.get("fy", p.get("f"))
        return np.array([[fx, 0.0, p["cx"]], [0.0, fy, p["cy"]], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> np.ndarray:
        """OpenCV distortion coefficients (k1, k2, p1, p2), zeros for pinhole models."""
        p = dict(zip(CAMERA_MODELS[self.model], self.params))
        return np.array([p.get("k1", p.get("k", 0.0)), p.get("k2", 0.0), p.get("p1", 0.0), p.get("p2", 0.0)], dtype=np.float64)

    def scaled(self, scale_x: float, scale_y: float | None = None) -> "Camera":
        """The same camera for an image resized by ``scale`` (pixel-centre convention kept)."""
        scale_y = scale_x if scale_y is None else scale_y
        width = int(round(self.width * scale_x))
        height = int(round(self.height * scale_y))
        params = list(self.params)
        for i, name in enumerate(CAMERA_MODELS[self.model]):
            if name in ("f", "fx", "cx"):
                params[i] *= scale_x if name != "f" else (scale_x + scale_y) / 2
            elif name in ("fy", "cy"):
                params[i] *= scale_y
        return Camera(self.model, width, height, tuple(params))


def opencv_to_pixel(points_xy: np.ndarray) -> np.ndarray:
    """OpenCV keypoint coordinates -> hierloc (COLMAP) pixel coordinates."""
    return np.asarray(points_xy, dtype=np.float64) + OPENCV_PIXEL_OFFSET


def qvec_to_rotmat(qvec) -> np.ndarray:
    q = np.asarray(qvec, dtype=np.float64)
    q = q / np.abs(q).max()  # first to the unit box: the norm of a quaternion with a 1e300 in it must not overflow
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    Rxx, Ryx, Rzx, Rxy, Ryy, Rzy, Rxz, Ryz, Rzz = R.flat
    K = (
        np.array(
            [
                [Rxx - Ryy - Rzz, 0, 0, 0],
                [Ryx + Rxy, Ryy - Rxx - Rzz, 0, 0],
                [Rzx + Rxz, Rzy + Ryz, Rzz - Rxx - Ryy, 0],
                [Ryz - Rzy, Rzx - Rxz, Rxy - Ryx, Rxx + Ryy + Rzz],
            ]
        )
        / 3.0
    )
    eigvals, eigvecs = np.linalg.eigh(K)
    qvec = eigvecs[[3, 0, 1, 2], np.argmax(eigvals)]
    if qvec[0] < 0:
        qvec = -qvec
    return qvec


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def pose_from_qt(qvec, tvec) -> np.ndarray:
    """A 4x4 pose from a COLMAP quaternion and translation (same direction as the input)."""
    return pose_matrix(qvec_to_rotmat(qvec), tvec)


def pose_to_qt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return rotmat_to_qvec(T[:3, :3]), np.array(T[:3, 3], dtype=np.float64)


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: ``camera_from_world`` <-> ``world_from_camera``."""
    R = T[:3, :3]
    t = T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def project(camera_from_world: np.ndarray, K: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points; returns (pixels Nx2 in hierloc convention, depths N)."""
    points_camera = transform_points(camera_from_world, points_world)
    depth = points_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = points_camera[:, :2] / depth[:, None]
    pixels = uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return pixels, depth


def rank_views_by_pose(world_from_cameras: np.ndarray, world_from_camera: np.ndarray, max_angle_deg: float = 60.0) -> np.ndarray:
    """Indices of ``world_from_cameras`` (M x 4 x 4) ordered as seen from ``world_from_camera``: those
    looking within ``max_angle_deg`` of its optical axis by camera-centre distance, then the others by
    angle (int64). Position alone would pick a view facing away; direction alone one across the scene."""
    poses = np.asarray(world_from_cameras, dtype=np.float64).reshape(-1, 4, 4)
    distance = np.linalg.norm(poses[:, :3, 3] - world_from_camera[:3, 3], axis=1)
    cos_angle = np.clip(poses[:, :3, 2] @ world_from_camera[:3, 2], -1.0, 1.0)
    facing = cos_angle >= np.cos(np.radians(max_angle_deg))
    near = np.flatnonzero(facing)[np.argsort(distance[facing], kind="stable")]
    rest = np.flatnonzero(~facing)[np.argsort(-cos_angle[~facing], kind="stable")]
    return np.concatenate([near, rest]).astype(np.int64)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle (degrees) of the rotation between two rotation matrices."""
    cos = np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def pose_error(world_from_camera_estimate: np.ndarray, world_from_camera_truth: np.ndarray) -> tuple[float, float]:
    """(position error in map units, rotation error in degrees) between two poses."""
    dt = float(np.linalg.norm(world_from_camera_estimate[:3, 3] - world_from_camera_truth[:3, 3]))
    return dt, rotation_angle_deg(world_from_camera_estimate[:3, :3], world_from_camera_truth[:3, :3])


def undistort_points(points_xy: np.ndarray, K: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Pixels of a camera with OpenCV ``distortion`` -> the pixels its pinhole part ``K`` would
    see (Nx2 float64; a copy of the input when there is no distortion).

    The one undistortion rule of hierloc (map building, the pose covariance). cx, cy are in
    hierloc pixels and so are the points: the 0.5 offset is a translation that cancels out.
    Iterated to convergence: OpenCV's default 5 fixed iterations leave errors in the corners.
    """
    import cv2

    points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    if not np.any(distortion) or not len(points):
        return points.copy()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    undistorted = cv2.undistortPoints(points.reshape(-1, 1, 2), K, np.asarray(distortion, np.float64), R=None, P=K, criteria=criteria)
    return undistorted.reshape(-1, 2)
