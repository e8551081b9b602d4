"""Map building: triangulate a hierloc map from images with known poses, or import one.

``build_map(images, profile)`` runs, for keyframes ``(name, path, camera, world_from_camera)``:

1. SIFT per keyframe (:class:`hierloc.features.SiftExtractor`, the profile's features settings,
   at ``BuildConfig.resize_max`` or else the query resolution ``features.resize_max``); the map
   stores each keyframe's camera at that working resolution, so its keypoints and its camera
   share one pixel frame;
2. pairs from the known poses: for each keyframe the ``num_pairs`` nearest camera centres among
   those whose optical axes are within ``max_view_angle_deg``;
3. mutual nearest neighbours with Lowe's ratio test, kept when their Sampson distance to the
   epipolar geometry of the known relative pose is under ``epipolar_px``;
4. tracks: union-find over the verified matches, best descriptor distance first; a match that
   would put two keypoints of one image into one track is refused (that edge only, not the
   track: measured on herzjesu, dropping whole conflicting tracks lost 10 % of the matched
   keypoints);
5. multi-view DLT triangulation, a few Gauss-Newton steps on the reprojection error, then
   per-observation checks (cheirality, ``max_reprojection_px``) that drop bad observations and
   re-triangulate, and a per-point triangulation-angle check;
6. the point's SIFT descriptor: the medoid of its observations' descriptors (the one with the
   smallest summed L2 distance to the others), as :mod:`hierloc.map` documents;
7. the point's FREAK descriptor (``points_freak``, for the Direct+FREAK baseline), computed at
   the SIFT keypoint of the medoid observation; FREAK cannot describe keypoints whose pattern
   leaves the image, so the next observation by medoid rank is used instead, and a point that
   no observation can describe is dropped (counted in the stats as ``points_without_freak``);
8. keyframe global descriptors via ``hierloc.retrieval.add_global_descriptors`` when that
   module and its model are available (a warning, and a map without them, otherwise).

``import_colmap`` converts an existing COLMAP reconstruction (3D points and tracks from the model,
keypoints and descriptors from ``database.db``); ``cli_*`` are the ``hierloc map`` verbs.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from .config import Profile, load_profile
from .features import SiftExtractor, read_image
from .geometry import Camera, invert_pose
from .map import Map
from .numba_setup import njit


@dataclass
class BuildConfig:
    resize_max: int | None = None  # longer side for map features; None: the profile's (query) size
    num_pairs: int = 5  # nearest keyframes matched per keyframe (10: same accuracy, 2x the time)
    max_view_angle_deg: float = 60.0  # optical axes further apart than this do not overlap
    ratio: float = 0.8  # Lowe's ratio (on L2 distances)
    epipolar_px: float = 2.0  # Sampson distance to the known epipolar geometry
    max_reprojection_px: float = 2.0  # per observation, at the working resolution
    min_triangulation_angle_deg: float = 1.5  # the widest pair of rays of a point
    refine_iterations: int = 3  # Gauss-Newton steps per triangulation
    freak: bool = True


# --- progress ------------------------------------------------------------------------------------
class Progress:
    """A one-line progress bar on stderr (redrawn on a terminal, every 10 % otherwise)."""

    def __init__(self, total: int, label: str, enabled: bool = True):
        self.total, self.label, self.enabled = total, label, enabled and total > 0
        self.count, self.start, self._last_decile = 0, time.perf_counter(), -1
        self.tty = sys.stderr.isatty()

    def update(self, step: int = 1) -> None:
        self.count += step
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        decile = 10 * self.count // self.total
        if self.tty or decile != self._last_decile or self.count == self.total:
            self._last_decile = decile
            width = 30
            filled = width * self.count // self.total
            line = f"{self.label}: [{'#' * filled}{'.' * (width - filled)}] {self.count}/{self.total} {elapsed:.1f}s"
            end = "\n" if self.count >= self.total or not self.tty else ""
            print(("\r" if self.tty else "") + line, end=end, file=sys.stderr, flush=True)


# --- features ------------------------------------------------------------------------------------
def undistort_keypoints(xy: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels of ``camera`` -> the pixels its pinhole part (``camera.K``) would see.

    Identity for pinhole models. The geometry of map building (epipolar checks, triangulation)
    runs on these; the map stores the measured keypoints with the distorted camera.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    distortion = camera.distortion
    if not distortion.any() or not len(xy):
        return xy
    # cx, cy are in hierloc pixels and so are the keypoints: the offset cancels out. Iterate to
    # convergence: the default 5 fixed iterations leave errors in the corners.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    undistorted = cv2.undistortPoints(xy.reshape(-1, 1, 2), camera.K, distortion, R=None, P=camera.K, criteria=criteria)
    return undistorted.reshape(-1, 2)


@dataclass
class _KeyframeFeatures:
    keypoints: np.ndarray  # float64 Nx2, hierloc pixels of the working image
    descriptors: np.ndarray  # uint8 Nx128
    camera: Camera  # working-resolution camera
    freak: np.ndarray | None  # uint8 Nx64
    freak_valid: np.ndarray | None  # bool N


_FREAK_BYTES = 64


def _resize_for(extractor: SiftExtractor, image: np.ndarray) -> np.ndarray:
    # The same rule as SiftExtractor, applied here so that FREAK sees the very image SIFT saw.
    height, width = image.shape[:2]
    scale = extractor.working_scale(width, height)
    if scale < 1.0:
        size = (int(round(width * scale)), int(round(height * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image


def compute_freak(freak, image: np.ndarray, keypoints_xy: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FREAK at hierloc-pixel keypoints: (descriptors uint8 Nx64, valid bool N)."""
    cv_keypoints = [
        cv2.KeyPoint(float(x) - 0.5, float(y) - 0.5, float(s), -1, 0, 0, i)
        for i, ((x, y), s) in enumerate(zip(keypoints_xy, sizes))
    ]
    descriptors = np.zeros((len(cv_keypoints), _FREAK_BYTES), dtype=np.uint8)
    valid = np.zeros(len(cv_keypoints), dtype=bool)
    if not cv_keypoints:
        return descriptors, valid
    kept, computed = freak.compute(image, cv_keypoints)
    if computed is not None and len(kept):
        ids = np.array([k.class_id for k in kept], dtype=np.int64)
        descriptors[ids] = computed
        valid[ids] = True
    return descriptors, valid


def extract_keyframes(images, extractor: SiftExtractor, with_freak: bool, progress: bool) -> list[_KeyframeFeatures]:
    freak = cv2.xfeatures2d.FREAK_create() if with_freak else None
    bar = Progress(len(images), "SIFT", progress)
    results = []
    for name, path, camera, _ in images:
        image = read_image(path)
        if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
            raise ValueError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]} but its camera says {camera.width}x{camera.height}"
            )
        working = _resize_for(extractor, image)
        features = extractor(working, camera)
        freak_descriptors = freak_valid = None
        if freak is not None:
            freak_descriptors, freak_valid = compute_freak(freak, working, features.keypoints, features.scales)
        results.append(_KeyframeFeatures(features.keypoints, features.descriptors, features.camera, freak_descriptors, freak_valid))
        bar.update()
    return results


# --- pairs and matching --------------------------------------------------------------------------
def select_pairs(world_from_camera: np.ndarray, num_pairs: int, max_view_angle_deg: float) -> np.ndarray:
    """Unique pairs (i < j): each keyframe's ``num_pairs`` nearest centres with overlapping views."""
    centres = world_from_camera[:, :3, 3]
    directions = world_from_camera[:, :3, 2]
    num = len(centres)
    if num < 2:
        return np.zeros((0, 2), dtype=np.int64)
    min_cos = np.cos(np.radians(max_view_angle_deg))
    # Cameras at the same centre (a rotating rig) have no baseline to triangulate with.
    extent = max(float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0))), 1e-12)
    k = min(num_pairs, num - 1)
    pairs = set()
    for i in range(num):  # row by row: memory stays O(K) for maps of many keyframes
        distance = np.linalg.norm(centres - centres[i], axis=1)
        allowed = (directions @ directions[i] >= min_cos) & (distance > 1e-9 * extent)
        allowed[i] = False
        candidates = np.flatnonzero(allowed)
        nearest = candidates[np.argsort(distance[candidates], kind="stable")[:k]]
        pairs.update((min(i, int(j)), max(i, int(j))) for j in nearest)
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def match_ratio_mutual(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float, return_distance: bool = False):
    """Mutual nearest neighbours passing Lowe's ratio test: int64 Mx2 (index in a, index in b),
    and with ``return_distance`` their L2 descriptor distances."""
    if len(desc_a) == 0 or len(desc_b) < 2:
        empty = np.zeros((0, 2), dtype=np.int64)
        return (empty, np.zeros(0)) if return_distance else empty
    a = desc_a.astype(np.float32)
    b = desc_b.astype(np.float32)
    # Squared distances built in place (temporaries of 2k x 2k cost more than the matmul).
    d2 = a @ b.T
    d2 *= -2.0
    d2 += (a * a).sum(1)[:, None]
    d2 += (b * b).sum(1)[None]
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(len(a))
    # argmin, then the min with the best masked: 5x faster than argpartition on 2k x 2k.
    nearest = np.argmin(d2, axis=1)
    best = d2[rows, nearest].copy()
    column_min = d2.min(axis=0)  # min along axis 0 is fast; argmin along it is not
    d2[rows, nearest] = np.inf
    second = d2.min(axis=1)
    keep = best < (ratio * ratio) * second  # ratio on distances = ratio^2 on squared distances
    mutual = best <= column_min[nearest]
    index = np.flatnonzero(keep & mutual)
    pairs = np.stack([index, nearest[index]], axis=1).astype(np.int64)
    return (pairs, np.sqrt(best[index])) if return_distance else pairs


def fundamental_from_poses(camera_from_world_a, K_a, camera_from_world_b, K_b) -> np.ndarray:
    """F with ``x_b^T F x_a = 0`` for pixels (hierloc convention) of the same point."""
    b_from_a = camera_from_world_b @ invert_pose(camera_from_world_a)
    R, t = b_from_a[:3, :3], b_from_a[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K_b).T @ (tx @ R) @ np.linalg.inv(K_a)


def sampson_distance(F: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray) -> np.ndarray:
    """First-order geometric distance (pixels) of correspondences to the epipolar geometry."""
    ha = np.column_stack([xy_a, np.ones(len(xy_a))])
    hb = np.column_stack([xy_b, np.ones(len(xy_b))])
    Fa = ha @ F.T
    Fb = hb @ F
    numerator = np.einsum("ij,ij->i", hb, Fa) ** 2
    denominator = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2
    return np.sqrt(numerator / np.maximum(denominator, 1e-300))


# --- tracks --------------------------------------------------------------------------------------
@njit(cache=True)
def _find(parent, node):
    root = node
    while parent[root] != root:
        root = parent[root]
    while parent[node] != root:  # path compression
        parent[node], node = root, parent[node]
    return root


@njit(cache=True)
def _greedy_union(num_nodes, node_image, edge_a, edge_b, num_images):
    """Union-find over edges in the given order, refusing a union that would put two keypoints
    of one image into one track. Returns (root per node, number of refused edges)."""
    parent = np.arange(num_nodes)
    size = np.ones(num_nodes, dtype=np.int64)
    next_member = np.arange(num_nodes)  # circular linked list of each component's nodes
    mark = np.full(num_images, -1, dtype=np.int64)
    refused = 0
    for e in range(len(edge_a)):
        ra = _find(parent, edge_a[e])
        rb = _find(parent, edge_b[e])
        if ra == rb:
            continue
        if size[ra] < size[rb]:
            ra, rb = rb, ra
        # A track holds at most one keypoint per image, so these walks are at most K long.
        node = ra
        while True:
            mark[node_image[node]] = e
            node = next_member[node]
            if node == ra:
                break
        conflict = False
        node = rb
        while True:
            if mark[node_image[node]] == e:
                conflict = True
                break
            node = next_member[node]
            if node == rb:
                break
        if conflict:
            refused += 1
            continue
        parent[rb] = ra
        size[ra] += size[rb]
        next_member[ra], next_member[rb] = next_member[rb], next_member[ra]
    for node in range(num_nodes):
        parent[node] = _find(parent, node)
    return parent, refused


def build_tracks(offsets: np.ndarray, matches: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Tracks from verified pairwise matches -> (obs_track, obs_image, obs_keypoint, refused).

    ``matches`` holds ``(i, j, M)`` with ``M`` an Mx2 array of keypoint indices in images i and
    j, or ``(i, j, M, distances)``. Matches are joined best (smallest descriptor distance) first;
    a match that would merge two keypoints of one image into one track is refused and counted,
    so an ambiguous match costs one edge instead of a whole track.
    """
    if not matches:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, 0
    edges = np.concatenate([np.stack([offsets[m[0]] + m[2][:, 0], offsets[m[1]] + m[2][:, 1]], axis=1) for m in matches])
    distances = np.concatenate([m[3] if len(m) > 3 else np.zeros(len(m[2])) for m in matches])
    order = np.argsort(distances, kind="stable")
    edges = edges[order].astype(np.int64)
    num_nodes = int(offsets[-1])
    node_image = (np.searchsorted(offsets, np.arange(num_nodes), side="right") - 1).astype(np.int64)
    root, refused = _greedy_union(num_nodes, node_image, edges[:, 0], edges[:, 1], len(offsets) - 1)
    nodes = np.unique(edges)
    labels = root[nodes]
    # A keypoint whose only matches were refused is a track of one: nothing to triangulate.
    _, inverse, counts = np.unique(labels, return_inverse=True, return_counts=True)
    nodes, labels = nodes[counts[inverse] >= 2], labels[counts[inverse] >= 2]
    _, track = np.unique(labels, return_inverse=True)
    image = node_image[nodes]
    return track.astype(np.int64), image, (nodes - offsets[image]).astype(np.int64), int(refused)


# --- triangulation -------------------------------------------------------------------------------
def triangulate_tracks(
    obs_track: np.ndarray,
    obs_image: np.ndarray,
    obs_xy: np.ndarray,
    camera_from_world: np.ndarray,
    K: np.ndarray,
    num_tracks: int,
    refine_iterations: int = 3,
) -> np.ndarray:
    """Multi-view DLT (normalized coordinates) refined by Gauss-Newton on pixel reprojection error.

    ``camera_from_world`` (Kx4x4) and ``K`` (Kx3x3) per image; the world must already be
    centred near the cameras (the caller shifts it) for the float64 DLT to be well conditioned.
    Returns Nx3 points; tracks with fewer than 2 observations come out NaN.
    """
    P = camera_from_world[obs_image, :3, :]  # O x 3 x 4
    Kinv = np.linalg.inv(K)[obs_image]
    normalized = np.einsum("oij,oj->oi", Kinv, np.column_stack([obs_xy, np.ones(len(obs_xy))]))
    rows_x = normalized[:, 0:1] * P[:, 2] - P[:, 0]
    rows_y = normalized[:, 1:2] * P[:, 2] - P[:, 1]
    AtA = np.zeros((num_tracks, 4, 4))
    np.add.at(AtA, obs_track, np.einsum("oi,oj->oij", rows_x, rows_x) + np.einsum("oi,oj->oij", rows_y, rows_y))
    _, vectors = np.linalg.eigh(AtA)
    homogeneous = vectors[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        points = homogeneous[:, :3] / homogeneous[:, 3:4]
    counts = np.bincount(obs_track, minlength=num_tracks)
    points[counts < 2] = np.nan
    KP = np.einsum("oij,ojk->oik", K[obs_image], P)  # pixel projection matrices, O x 3 x 4
    for _ in range(refine_iterations):
        X = points[obs_track]
        projected = np.einsum("oij,oj->oi", KP[:, :, :3], X) + KP[:, :, 3]
        z = projected[:, 2]
        ok = np.isfinite(z) & (np.abs(z) > 1e-12)
        z = np.where(ok, z, 1.0)
        u, v = projected[:, 0] / z, projected[:, 1] / z
        residual = np.stack([u - obs_xy[:, 0], v - obs_xy[:, 1]], axis=1)
        J = np.stack(
            [(KP[:, 0, :3] - u[:, None] * KP[:, 2, :3]) / z[:, None], (KP[:, 1, :3] - v[:, None] * KP[:, 2, :3]) / z[:, None]],
            axis=1,
        )  # O x 2 x 3
        J[~ok] = 0.0
        residual[~ok] = 0.0
        JtJ = np.zeros((num_tracks, 3, 3))
        Jtr = np.zeros((num_tracks, 3))
        np.add.at(JtJ, obs_track, np.einsum("oki,okj->oij", J, J))
        np.add.at(Jtr, obs_track, np.einsum("oki,ok->oi", J, residual))
        JtJ += np.eye(3) * 1e-9 * np.maximum(np.trace(JtJ, axis1=1, axis2=2), 1e-12)[:, None, None]
        finite = np.isfinite(points).all(axis=1) & np.isfinite(JtJ).all(axis=(1, 2))
        step = np.zeros_like(points)
        step[finite] = np.linalg.solve(JtJ[finite], Jtr[finite][:, :, None])[:, :, 0]
        points = points - step
    return points


def reproject(points, obs_track, obs_image, obs_xy, camera_from_world, K) -> tuple[np.ndarray, np.ndarray]:
    """(reprojection error px, depth) per observation, pinhole (``obs_xy`` undistorted)."""
    X = points[obs_track]
    camera_points = np.einsum("oij,oj->oi", camera_from_world[obs_image, :3, :3], X) + camera_from_world[obs_image, :3, 3]
    depth = camera_points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = np.einsum("oij,oj->oi", K[obs_image], camera_points)
        uv = uvw[:, :2] / uvw[:, 2:3]
        error = np.linalg.norm(uv - obs_xy, axis=1)
    error[~np.isfinite(error)] = np.inf
    return error, depth


def max_triangulation_angle(points, obs_track, obs_image, centres, num_tracks) -> np.ndarray:
    """The widest angle (degrees) between two viewing rays of each point."""
    rays = points[obs_track] - centres[obs_image]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    order = np.argsort(obs_track, kind="stable")
    counts = np.bincount(obs_track, minlength=num_tracks)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    angles = np.zeros(num_tracks)
    for length in np.unique(counts[counts >= 2]):
        tracks = np.flatnonzero(counts == length)
        index = order[starts[tracks][:, None] + np.arange(length)]
        r = rays[index]  # n x L x 3
        cos = np.einsum("nid,njd->nij", r, r).min(axis=(1, 2))
        angles[tracks] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return angles


def medoid_ranks(obs_track: np.ndarray, descriptors: np.ndarray, num_tracks: int) -> np.ndarray:
    """Per observation, its rank within its track by summed L2 distance to the track's others
    (0 = the medoid; ties broken by observation order)."""
    order = np.argsort(obs_track, kind="stable")
    counts = np.bincount(obs_track, minlength=num_tracks)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ranks = np.zeros(len(obs_track), dtype=np.int64)
    for length in np.unique(counts[counts >= 1]):
        tracks = np.flatnonzero(counts == length)
        index = order[starts[tracks][:, None] + np.arange(length)]  # n x L observation ids
        d = descriptors[index].astype(np.float32)
        squared = (d * d).sum(-1)
        d2 = squared[:, :, None] + squared[:, None, :] - 2.0 * np.einsum("nid,njd->nij", d, d)
        total = np.sqrt(np.maximum(d2, 0.0)).sum(-1)
        rank_of = np.argsort(np.argsort(total, axis=1, kind="stable"), axis=1, kind="stable")
        ranks[index] = rank_of
    return ranks


def _filter_and_triangulate(obs_track, obs_image, obs_xy, camera_from_world, K, centres, config: BuildConfig):
    """Triangulate, drop bad observations, re-triangulate until stable, then the angle filter."""
    num_tracks = int(obs_track.max()) + 1 if len(obs_track) else 0
    keep = np.ones(len(obs_track), dtype=bool)
    points = np.zeros((num_tracks, 3))
    for _ in range(4):
        points = triangulate_tracks(
            obs_track[keep], obs_image[keep], obs_xy[keep], camera_from_world, K, num_tracks, config.refine_iterations
        )
        error, depth = reproject(points, obs_track, obs_image, obs_xy, camera_from_world, K)
        good = keep & (depth > 0) & (error <= config.max_reprojection_px)
        # Tracks reduced below two observations cannot be triangulated at all.
        good &= np.bincount(obs_track[good], minlength=num_tracks)[obs_track] >= 2
        if (good == keep).all():
            break
        keep = good
    angles = max_triangulation_angle(points, obs_track[keep], obs_image[keep], centres, num_tracks)
    valid_track = np.isfinite(points).all(axis=1) & (np.bincount(obs_track[keep], minlength=num_tracks) >= 2)
    valid_track &= angles >= config.min_triangulation_angle_deg
    keep &= valid_track[obs_track]
    return points, keep, valid_track


# --- the entry function --------------------------------------------------------------------------
def build_map(
    images,
    profile: Profile | None = None,
    units: str = "metres",
    progress: bool = True,
    retrieval: bool = True,
    config: BuildConfig | None = None,
) -> tuple[Map, dict]:
    """Triangulate a map from ``[(name, image path, Camera, world_from_camera)]`` -> (Map, stats)."""
    started = time.perf_counter()
    profile = profile or load_profile("default")
    config = config or BuildConfig()
    images = [(str(n), Path(p), c, np.asarray(T, dtype=np.float64)) for n, p, c, T in images]
    if not images:
        raise ValueError("build_map: no images")
    features_config = profile.features
    if config.resize_max is not None:
        features_config = replace(features_config, resize_max=int(config.resize_max))
    extractor = SiftExtractor(features_config)
    timings = {}

    t0 = time.perf_counter()
    keyframes = extract_keyframes(images, extractor, config.freak, progress)
    timings["features_s"] = time.perf_counter() - t0

    world_from_camera = np.stack([T for _, _, _, T in images])
    # Shift the world to the cameras' centroid: keeps the DLT well conditioned for maps in
    # large coordinates (UTM). Points are shifted back before they are stored.
    origin = world_from_camera[:, :3, 3].mean(axis=0)
    shifted = world_from_camera.copy()
    shifted[:, :3, 3] -= origin
    camera_from_world = np.stack([invert_pose(T) for T in shifted])
    K = np.stack([kf.camera.K for kf in keyframes])
    centres = shifted[:, :3, 3]

    t0 = time.perf_counter()
    pairs = select_pairs(world_from_camera, config.num_pairs, config.max_view_angle_deg)
    bar = Progress(len(pairs), "matching", progress)
    matches = []
    raw_matches = 0
    for i, j in pairs:
        m, descriptor_distance = match_ratio_mutual(
            keyframes[i].descriptors, keyframes[j].descriptors, config.ratio, return_distance=True
        )
        raw_matches += len(m)
        if len(m):
            F = fundamental_from_poses(camera_from_world[i], K[i], camera_from_world[j], K[j])
            epipolar = sampson_distance(
                F,
                undistort_keypoints(keyframes[i].keypoints[m[:, 0]], keyframes[i].camera),
                undistort_keypoints(keyframes[j].keypoints[m[:, 1]], keyframes[j].camera),
            )
            verified = epipolar <= config.epipolar_px
            m, descriptor_distance = m[verified], descriptor_distance[verified]
        if len(m):
            matches.append((int(i), int(j), m, descriptor_distance))
        bar.update()
    timings["matching_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    offsets = np.concatenate([[0], np.cumsum([len(kf.keypoints) for kf in keyframes])]).astype(np.int64)
    obs_track, obs_image, obs_keypoint, conflicts = build_tracks(offsets, matches)
    all_xy = np.concatenate([kf.keypoints for kf in keyframes]) if offsets[-1] else np.zeros((0, 2))
    all_pinhole_xy = (
        np.concatenate([undistort_keypoints(kf.keypoints, kf.camera) for kf in keyframes]) if offsets[-1] else all_xy
    )
    all_desc = np.concatenate([kf.descriptors for kf in keyframes]) if offsets[-1] else np.zeros((0, 128), np.uint8)
    obs_global = offsets[obs_image] + obs_keypoint
    obs_xy = all_xy[obs_global]
    points, keep, valid_track = _filter_and_triangulate(
        obs_track, obs_image, all_pinhole_xy[obs_global], camera_from_world, K, centres, config
    )
    timings["triangulation_s"] = time.perf_counter() - t0

    # Renumber surviving tracks 0..P-1 and keep only their surviving observations.
    new_index = np.cumsum(valid_track) - 1
    obs_track, obs_image, obs_global, obs_xy = (
        new_index[obs_track[keep]], obs_image[keep], obs_global[keep], obs_xy[keep]
    )
    points = points[valid_track]
    num_points = len(points)
    ranks = medoid_ranks(obs_track, all_desc[obs_global], num_points)

    points_freak = None
    without_freak = 0
    if config.freak:
        all_freak = np.concatenate([kf.freak for kf in keyframes])
        all_valid = np.concatenate([kf.freak_valid for kf in keyframes])
        # Best-ranked observation with a valid FREAK: sort by (track, not valid, rank).
        order = np.lexsort((ranks, ~all_valid[obs_global], obs_track))
        first = order[np.concatenate([[True], obs_track[order][1:] != obs_track[order][:-1]])] if len(order) else order
        has_freak = all_valid[obs_global[first]]
        without_freak = int((~has_freak).sum())
        if without_freak:
            survivors = np.flatnonzero(has_freak)
            remap = -np.ones(num_points, dtype=np.int64)
            remap[survivors] = np.arange(len(survivors))
            obs_keep = has_freak[obs_track]
            obs_track, obs_image, obs_global, obs_xy, ranks = (
                remap[obs_track[obs_keep]], obs_image[obs_keep], obs_global[obs_keep], obs_xy[obs_keep], ranks[obs_keep]
            )
            points = points[survivors]
            first = first[has_freak]
            first = np.searchsorted(np.flatnonzero(obs_keep), first)
            num_points = len(points)
        points_freak = all_freak[obs_global[first]] if num_points else np.zeros((0, _FREAK_BYTES), np.uint8)

    medoid_obs = np.zeros(num_points, dtype=np.int64)
    medoid_obs[obs_track[ranks == 0]] = np.flatnonzero(ranks == 0)
    points_descriptor = all_desc[obs_global[medoid_obs]] if num_points else np.zeros((0, 128), np.uint8)
    errors, _ = reproject(points, obs_track, obs_image, all_pinhole_xy[obs_global], camera_from_world, K)

    cameras: list[Camera] = []
    keyframe_camera = []
    for kf in keyframes:
        if kf.camera not in cameras:
            cameras.append(kf.camera)
        keyframe_camera.append(cameras.index(kf.camera))

    track_lengths = np.bincount(obs_track, minlength=num_points) if num_points else np.zeros(0)
    stats = {
        "keyframes": len(images),
        "pairs": int(len(pairs)),
        "ratio_matches": int(raw_matches),
        "verified_matches": int(sum(len(m[2]) for m in matches)),
        "matches_refused_conflict": int(conflicts),
        "points": int(num_points),
        "observations": int(len(obs_track)),
        "mean_track_length": float(track_lengths.mean()) if num_points else 0.0,
        "median_reprojection_error_px": float(np.median(errors)) if len(errors) else float("nan"),
        "points_without_freak": without_freak,
        "working_cameras": [c.to_string() for c in cameras],
        **{k: round(v, 3) for k, v in timings.items()},
    }
    built = Map.from_observations(
        keyframe_names=[name for name, _, _, _ in images],
        cameras=cameras,
        keyframe_camera=np.array(keyframe_camera, dtype=np.int32),
        keyframe_world_from_camera=world_from_camera,
        points_xyz=points + origin,
        points_descriptor=points_descriptor,
        obs_keyframe=obs_image,
        obs_point=obs_track,
        obs_xy=obs_xy,
        units=units,
        metadata={"build": {"config": asdict(config), "features": asdict(features_config)}},
        points_freak=points_freak,
    )
    if retrieval:
        built = _with_global_descriptors(built, [path for _, path, _, _ in images], profile)
    stats["build_time_s"] = round(time.perf_counter() - started, 3)
    built.metadata["build"]["stats"] = _json_stats({k: v for k, v in stats.items() if k != "working_cameras"})
    return built, stats


def _json_stats(stats: dict) -> dict:
    # NaN (no observations) is not JSON: the manifest stores null instead.
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in stats.items()}


def _with_global_descriptors(built: Map, image_paths: list[Path], profile: Profile) -> Map:
    try:
        from .retrieval import add_global_descriptors

        return add_global_descriptors(built, image_paths, profile)
    except (ImportError, FileNotFoundError) as error:
        print(f"hierloc: warning: no keyframe global descriptors ({error}); the map is saved without them", file=sys.stderr)
        return built


def reprojection_errors(built: Map) -> np.ndarray:
    """Per observation (keyframe-major order), the distance in pixels between the keypoint and
    its point projected with the keyframe's camera (OpenCV's distortion model)."""
    errors = np.zeros(built.num_observations)
    indptr = built.keyframe_obs_indptr
    for k in range(built.num_keyframes):
        start, end = int(indptr[k]), int(indptr[k + 1])
        if start == end:
            continue
        camera = built.keyframe_camera_model(k)
        camera_from_world = invert_pose(built.keyframe_world_from_camera[k])
        rvec, _ = cv2.Rodrigues(camera_from_world[:3, :3])
        # cv2 adds no pixel offset: with hierloc's K it projects to hierloc pixels directly.
        projected, _ = cv2.projectPoints(
            np.asarray(built.points_xyz[built.keyframe_obs_point[start:end]], dtype=np.float64),
            rvec, camera_from_world[:3, 3], camera.K, camera.distortion,
        )
        errors[start:end] = np.linalg.norm(projected[:, 0] - built.keyframe_obs_xy[start:end], axis=1)
    return errors


def build_map_from_colmap(model_dir, images_dir, profile: Profile | None = None, **kwargs) -> tuple[Map, dict]:
    """``build_map`` on the registered images of a COLMAP model (its points3D are ignored)."""
    from .formats.colmap import read_model

    model = read_model(model_dir)
    images_dir = Path(images_dir)
    images = [
        (image.name, images_dir / image.name, model.cameras[image.camera_id], image.world_from_camera)
        for _, image in sorted(model.images.items())
    ]
    return build_map(images, profile, **kwargs)


# --- import of an existing COLMAP reconstruction -------------------------------------------------
def import_colmap(
    sparse_dir,
    database,
    images_dir=None,
    profile: Profile | None = None,
    units: str = "unknown",
    retrieval: bool = True,
    freak: bool = True,
) -> tuple[Map, dict]:
    """A map from a COLMAP reconstruction: its cameras, poses, 3D points and tracks; keypoints
    and descriptors from ``database.db``. Keypoints stay at the model's camera resolution."""
    from .formats.colmap import ColmapError, read_database, read_model

    started = time.perf_counter()
    profile = profile or load_profile("default")
    model = read_model(sparse_dir)
    _, db_images = read_database(database)
    image_ids = sorted(model.images)
    keyframe_of = {image_id: k for k, image_id in enumerate(image_ids)}
    camera_ids = sorted({model.images[i].camera_id for i in image_ids})
    cameras = [model.cameras[c] for c in camera_ids]
    db_rows = []
    for image_id in image_ids:
        image = model.images[image_id]
        if image.name not in db_images:
            raise ColmapError(f"{database}: image {image.name!r} of the model {sparse_dir} is not in the database")
        db_rows.append(db_images[image.name])

    obs_point, obs_keyframe, obs_keypoint = [], [], []
    point_ids = sorted(model.points3D)
    for p, point_id in enumerate(point_ids):
        point = model.points3D[point_id]
        for image_id, index in zip(point.image_ids, point.point2D_idxs):
            k = keyframe_of[int(image_id)]
            if not 0 <= index < len(db_rows[k].keypoints):
                raise ColmapError(
                    f"{database}: point {point_id} of {sparse_dir} observes keypoint {index} of "
                    f"{db_rows[k].name}, which has {len(db_rows[k].keypoints)} keypoints"
                )
            obs_point.append(p)
            obs_keyframe.append(k)
            obs_keypoint.append(int(index))
    obs_point = np.array(obs_point, dtype=np.int64)
    obs_keyframe = np.array(obs_keyframe, dtype=np.int64)
    obs_keypoint = np.array(obs_keypoint, dtype=np.int64)
    # Keypoints from the database; the model's POINTS2D are the same keypoints in the same
    # order when the model was made from this database, which is checked where it has them.
    obs_xy = np.array([db_rows[k].keypoints[i] for k, i in zip(obs_keyframe, obs_keypoint)]).reshape(-1, 2)
    by_keyframe = np.argsort(obs_keyframe, kind="stable")
    bounds = np.searchsorted(obs_keyframe[by_keyframe], np.arange(len(image_ids) + 1))
    observations_of = [by_keyframe[bounds[k] : bounds[k + 1]] for k in range(len(image_ids))]
    for k, image_id in enumerate(image_ids):
        model_xy = model.images[image_id].xys
        mine = observations_of[k]
        if len(model_xy) and len(mine):
            if len(model_xy) != len(db_rows[k].keypoints) or np.abs(model_xy[obs_keypoint[mine]] - obs_xy[mine]).max() > 1e-2:
                raise ColmapError(
                    f"{database}: the keypoints of {db_rows[k].name} differ from the POINTS2D of {sparse_dir} "
                    "(is this the database the model was reconstructed from?)"
                )
    obs_desc = np.array([db_rows[k].descriptors[i] for k, i in zip(obs_keyframe, obs_keypoint)], dtype=np.uint8).reshape(-1, 128)
    num_points = len(point_ids)
    ranks = medoid_ranks(obs_point, obs_desc, num_points)
    medoid = np.zeros(num_points, dtype=np.int64)
    medoid[obs_point[ranks == 0]] = np.flatnonzero(ranks == 0)
    points_xyz = np.array([model.points3D[i].xyz for i in point_ids]).reshape(-1, 3)

    points_freak = None
    without_freak = 0
    if freak:
        if images_dir is None:
            raise ValueError("import_colmap: FREAK descriptors need the images (images_dir), or pass freak=False")
        freak_extractor = cv2.xfeatures2d.FREAK_create()
        obs_freak = np.zeros((len(obs_point), _FREAK_BYTES), dtype=np.uint8)
        obs_valid = np.zeros(len(obs_point), dtype=bool)
        for k, row in enumerate(db_rows):
            mine = observations_of[k]
            if not len(mine):
                continue
            image = read_image(Path(images_dir) / row.name)
            obs_freak[mine], obs_valid[mine] = compute_freak(freak_extractor, image, obs_xy[mine], row.sizes[obs_keypoint[mine]])
        order = np.lexsort((ranks, ~obs_valid, obs_point))
        first = order[np.concatenate([[True], obs_point[order][1:] != obs_point[order][:-1]])] if len(order) else order
        has = obs_valid[first]
        without_freak = int((~has).sum())
        survivors = np.flatnonzero(has)
        remap = -np.ones(num_points, dtype=np.int64)
        remap[survivors] = np.arange(len(survivors))
        obs_keep = has[obs_point]
        points_freak = obs_freak[first[has]]
        points_xyz = points_xyz[survivors]
        medoid = medoid[survivors]
        descriptors = obs_desc[medoid]
        obs_point, obs_keyframe, obs_xy = remap[obs_point[obs_keep]], obs_keyframe[obs_keep], obs_xy[obs_keep]
        num_points = len(survivors)
    else:
        descriptors = obs_desc[medoid]

    built = Map.from_observations(
        keyframe_names=[model.images[i].name for i in image_ids],
        cameras=cameras,
        keyframe_camera=np.array([camera_ids.index(model.images[i].camera_id) for i in image_ids], dtype=np.int32),
        keyframe_world_from_camera=np.stack([model.images[i].world_from_camera for i in image_ids]) if image_ids else np.zeros((0, 4, 4)),
        points_xyz=points_xyz,
        points_descriptor=descriptors.reshape(-1, 128),
        obs_keyframe=obs_keyframe,
        obs_point=obs_point,
        obs_xy=obs_xy,
        units=units,
        metadata={"source": {"colmap_model": str(sparse_dir), "database": str(database)}},
        points_freak=points_freak,
    )
    if retrieval:
        if images_dir is None:
            raise ValueError("import_colmap: global descriptors need the images (images_dir), or pass retrieval=False")
        built = _with_global_descriptors(built, [Path(images_dir) / name for name in built.keyframe_names], profile)
    errors = reprojection_errors(built)
    tracks = built.track_lengths()
    stats = {
        "keyframes": built.num_keyframes,
        "points": built.num_points,
        "observations": built.num_observations,
        "mean_track_length": float(tracks.mean()) if len(tracks) else 0.0,
        "median_reprojection_error_px": float(np.median(errors)) if len(errors) else float("nan"),
        "points_without_freak": without_freak,
        "build_time_s": round(time.perf_counter() - started, 3),
    }
    built.metadata["build"] = {"stats": _json_stats(stats)}
    return built, stats


# --- CLI entry functions -------------------------------------------------------------------------
def _print_stats(stats: dict, out) -> None:
    print(f"map written to {out}")
    for key in ("keyframes", "points", "observations", "mean_track_length", "median_reprojection_error_px", "build_time_s"):
        if key in stats:
            value = stats[key]
            print(f"  {key}: {value:.3f}" if isinstance(value, float) else f"  {key}: {value}")
    extras = {k: v for k, v in stats.items() if k not in ("keyframes", "points", "observations", "mean_track_length",
                                                          "median_reprojection_error_px", "build_time_s")}
    if extras:
        print("  " + ", ".join(f"{k}={v}" for k, v in extras.items()))


def cli_build(args) -> int:
    built, stats = build_map_from_colmap(
        args.colmap, args.images, load_profile(args.profile), units=args.units, retrieval=not args.no_retrieval
    )
    built.save(args.out)
    _print_stats(stats, args.out)
    return 0


def cli_import_colmap(args) -> int:
    built, stats = import_colmap(
        args.sparse, args.database, args.images, load_profile(args.profile), units=args.units, retrieval=not args.no_retrieval
    )
    built.save(args.out)
    _print_stats(stats, args.out)
    return 0


def cli_import_kapture(args) -> int:
    from .formats.kapture import read_kapture, resolve_kapture_dir

    folder = resolve_kapture_dir(args.kapture, "mapping")
    images = read_kapture(folder)
    built, stats = build_map(images, load_profile(args.profile), units="metres", retrieval=not args.no_retrieval)
    built.metadata["source"] = {"kapture": str(folder)}
    built.save(args.out)
    _print_stats(stats, args.out)
    return 0
