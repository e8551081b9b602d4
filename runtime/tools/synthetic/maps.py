"""Large synthetic maps built directly, without rendering (:func:`synthetic_map`): keyframes along a
trajectory, each point seen by a few consecutive keyframes, random SIFT-like descriptors."""

from __future__ import annotations

import numpy as np

from ...geometry import Camera, invert_pose


# --- large synthetic maps ---------------------------------------------------------------------
def synthetic_trajectory(num_keyframes: int, spacing: float = 1.0, seed: int = 0) -> np.ndarray:
    """world_from_camera Kx4x4 of a forward-looking camera driving a smooth winding path."""
    rng = np.random.default_rng(seed)
    turn = rng.standard_normal(num_keyframes) * 0.02
    window = min(15, num_keyframes)  # np.convolve's "same" is only that when the window is shorter
    turn = np.convolve(turn, np.ones(window) / window, mode="same")  # gentle curves, no jerks
    heading = np.cumsum(turn)
    steps = spacing * np.column_stack([np.cos(heading), np.sin(heading), np.zeros(num_keyframes)])
    positions = np.cumsum(steps, axis=0) - steps[0] + np.array([0.0, 0.0, 1.5])
    forward = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(num_keyframes)])
    right = np.column_stack([np.sin(heading), -np.cos(heading), np.zeros(num_keyframes)])
    down = np.tile([0.0, 0.0, -1.0], (num_keyframes, 1))
    poses = np.zeros((num_keyframes, 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = right, down, forward
    poses[:, :3, 3] = positions
    poses[:, 3, 3] = 1.0
    return poses


def random_sift_descriptors(rng: np.random.Generator, count: int, chunk: int = 65536) -> np.ndarray:
    """uint8 Nx128 descriptors shaped like SIFT's: non-negative, sparse-ish, L2 norm ~512."""
    out = np.empty((count, 128), np.uint8)
    for start in range(0, count, chunk):
        d = rng.standard_exponential((min(chunk, count - start), 128), dtype=np.float32) ** 2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d = np.minimum(d, 0.2)  # SIFT's clamp before renormalising
        d *= 512.0 / np.linalg.norm(d, axis=1, keepdims=True)
        out[start : start + len(d)] = np.minimum(np.rint(d), 255)
    return out


def synthetic_map(
    num_keyframes: int,
    num_points: int,
    observations_per_point: float = 4.0,
    seed: int = 0,
    camera: Camera | None = None,
    pixel_noise: float = 0.5,
):
    """A random map of any size with realistic covisibility, built without rendering.

    Keyframes follow :func:`synthetic_trajectory` (1 m apart, looking ahead). Each point is placed
    in front of its last observer (random pixel, depth 2-30 m) and seen by a run of consecutive
    keyframes before it (mean length ``observations_per_point``, at least 2); observations are
    the true projections plus Gaussian noise, and only those inside the image are kept.
    The paper's size (1,400 keyframes, 455k points) takes a few seconds."""
    from ...map import Map

    if num_keyframes < 2:
        raise ValueError(f"synthetic_map needs at least 2 keyframes, got {num_keyframes}")
    if num_points < 0 or observations_per_point < 2:
        raise ValueError(f"need num_points >= 0 and observations_per_point >= 2, got {num_points}, {observations_per_point}")
    camera = camera or Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    rng = np.random.default_rng(seed)
    world_from_camera = synthetic_trajectory(num_keyframes, seed=seed)
    camera_from_world = np.array([invert_pose(T) for T in world_from_camera])
    K = camera.K
    max_track = int(min(num_keyframes, max(2, round(3 * observations_per_point))))

    xyz_parts, obs_parts, total = [], [], 0
    while total < num_points:
        batch = int((num_points - total) * 1.15) + 16
        track = np.clip(2 + rng.poisson(observations_per_point - 2, batch), 2, max_track)
        last = rng.integers(track - 1, num_keyframes)  # last observer; the run ends there
        pixels = rng.uniform([20, 20], [camera.width - 20, camera.height - 20], size=(batch, 2))
        depth = rng.uniform(2.0, 30.0, batch)
        rays = np.column_stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(batch)])
        points_camera = rays * depth[:, None]
        wfc = world_from_camera[last]
        xyz = np.einsum("nij,nj->ni", wfc[:, :3, :3], points_camera) + wfc[:, :3, 3]
        obs_point, obs_keyframe, obs_xy = [], [], []
        for step in range(max_track):
            has = np.flatnonzero(track > step)
            keyframe = last[has] - step
            cfw = camera_from_world[keyframe]
            pc = np.einsum("nij,nj->ni", cfw[:, :3, :3], xyz[has]) + cfw[:, :3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            uv += rng.standard_normal(uv.shape) * pixel_noise
            ok = (pc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
            obs_point.append(has[ok])
            obs_keyframe.append(keyframe[ok])
            obs_xy.append(uv[ok])
        obs_point = np.concatenate(obs_point)
        obs_keyframe = np.concatenate(obs_keyframe)
        obs_xy = np.concatenate(obs_xy)
        seen = np.bincount(obs_point, minlength=batch)
        keep = np.flatnonzero(seen >= 2)[: num_points - total]
        new_index = np.full(batch, -1, np.int64)
        new_index[keep] = np.arange(len(keep)) + total
        kept_obs = new_index[obs_point] >= 0
        xyz_parts.append(xyz[keep])
        obs_parts.append((obs_keyframe[kept_obs], new_index[obs_point[kept_obs]], obs_xy[kept_obs]))
        total += len(keep)

    points_xyz = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))
    obs_keyframe = np.concatenate([p[0] for p in obs_parts]) if obs_parts else np.zeros(0, np.int64)
    obs_point = np.concatenate([p[1] for p in obs_parts]) if obs_parts else np.zeros(0, np.int64)
    obs_xy = np.concatenate([p[2] for p in obs_parts]) if obs_parts else np.zeros((0, 2))
    return Map.from_observations(
        keyframe_names=[f"kf_{k:05d}.png" for k in range(num_keyframes)],
        cameras=[camera],
        keyframe_camera=np.zeros(num_keyframes, np.int32),
        keyframe_world_from_camera=world_from_camera,
        points_xyz=points_xyz,
        points_descriptor=random_sift_descriptors(rng, len(points_xyz)),
        obs_keyframe=obs_keyframe,
        obs_point=obs_point,
        obs_xy=obs_xy,
        # random SIFT-like descriptors of no particular kind: recorded as the default profile's
        metadata={"source": "hierloc.tools.synthetic.synthetic_map", "seed": int(seed), "local_descriptor": {"kind": "rootsift"}},
    )
