"""Tracks and triangulation for map building from known poses (:mod:`hierloc.build.builder`).

Union-find over verified pairwise matches (best first, refusing a match that would put two
keypoints of one image into one track), multi-view DLT refined by Gauss-Newton on the
reprojection error, per-observation cheirality and reprojection checks, the triangulation-angle
check, and each point's medoid descriptor.
"""

from __future__ import annotations

import numpy as np

from ..localize.clustering import find_root
from ..numba_setup import njit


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
        ra = find_root(parent, edge_a[e])
        rb = find_root(parent, edge_b[e])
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
        parent[node] = find_root(parent, node)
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


def filter_and_triangulate(obs_track, obs_image, obs_xy, camera_from_world, K, centres, config):
    """Robust initialisation (:func:`split_tracks`), triangulation, drop bad observations and
    re-triangulate until stable, then the angle filter on the whole track (its widest pair of rays).

    ``config``: a :class:`hierloc.config.BuildConfig` (max_points_per_track, triangulation_samples,
    refine_iterations, max_reprojection_px, min_triangulation_angle_deg). Returns (track per
    observation, points, observation kept, track valid, counts of what each rule dropped)."""
    keep = np.ones(len(obs_track), dtype=bool)
    counts = {}
    if config.max_points_per_track > 0:
        tracks_in = int(obs_track.max()) + 1 if len(obs_track) else 0
        split, narrow = split_tracks(obs_track, obs_image, obs_xy, camera_from_world, K, centres, config)
        keep = split >= 0
        counts["observations_without_point"] = int((~keep).sum())
        counts["tracks_without_point"] = tracks_in - len(np.unique(obs_track[keep]))
        counts["tracks_too_narrow"] = int(narrow.sum())  # of those: no two rays min_triangulation_angle_deg apart
        counts["points_from_splits"] = int(split.max()) + 1 - (tracks_in - counts["tracks_without_point"]) if keep.any() else 0
        obs_track = np.where(keep, split, 0)
    num_tracks = int(obs_track.max()) + 1 if len(obs_track) else 0
    points = np.zeros((num_tracks, 3))
    initial = keep.copy()
    present = np.bincount(obs_track[keep], minlength=num_tracks) > 0  # not the filler track 0 of dropped observations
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
    counts["observations_dropped_reprojection"] = int((initial & ~keep).sum())
    angles = max_triangulation_angle(points, obs_track[keep], obs_image[keep], centres, num_tracks)
    valid_track = np.isfinite(points).all(axis=1) & (np.bincount(obs_track[keep], minlength=num_tracks) >= 2)
    counts["points_dropped_reprojection"] = int((present & ~valid_track).sum())
    wide = angles >= config.min_triangulation_angle_deg
    counts["points_dropped_angle"] = int((valid_track & ~wide).sum())
    valid_track &= wide
    keep &= valid_track[obs_track]
    return obs_track, points, keep, valid_track, counts


# --- robust initialisation: one or more points per track -----------------------------------------
@njit(cache=True)
def _two_view_point(Pa, xa, Pb, xb):
    """Linear triangulation of one normalized correspondence: the least-squares X of the four
    DLT rows, by the 3x3 normal equations and Cramer's rule (numba's SVD needs scipy's LAPACK)."""
    A = np.empty((4, 4))
    for c in range(4):
        A[0, c] = xa[0] * Pa[2, c] - Pa[0, c]
        A[1, c] = xa[1] * Pa[2, c] - Pa[1, c]
        A[2, c] = xb[0] * Pb[2, c] - Pb[0, c]
        A[3, c] = xb[1] * Pb[2, c] - Pb[1, c]
    M = np.zeros((3, 3))
    r = np.zeros(3)
    for i in range(3):
        for k in range(4):
            r[i] -= A[k, i] * A[k, 3]
            for j in range(3):
                M[i, j] += A[k, i] * A[k, j]
    out = np.empty(3)
    det = _det3(M)
    if not abs(det) > 1e-300:
        out[:] = np.nan
        return out
    for c in range(3):
        Mc = M.copy()
        Mc[:, c] = r
        out[c] = _det3(Mc) / det
    return out


@njit(cache=True)
def _det3(M):
    return (
        M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
        - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
        + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0])
    )


@njit(cache=True)
def _pixel_error(KP, X, xy):
    """(pixel reprojection error, depth) of X under the pixel projection matrix KP (3x4)."""
    u = KP[0, 0] * X[0] + KP[0, 1] * X[1] + KP[0, 2] * X[2] + KP[0, 3]
    v = KP[1, 0] * X[0] + KP[1, 1] * X[1] + KP[1, 2] * X[2] + KP[1, 3]
    w = KP[2, 0] * X[0] + KP[2, 1] * X[1] + KP[2, 2] * X[2] + KP[2, 3]
    if not w > 1e-12:
        return np.inf, w
    return np.hypot(u / w - xy[0], v / w - xy[1]), w


@njit(cache=True)
def _split_tracks(starts, counts, P, KP, normalized, xy, centres_obs, max_error, min_cos, max_points, max_samples):
    """Per track (observations ``starts[t]:starts[t]+counts[t]``, sorted by track), the point of
    the two-view sample with the most inliers (reprojection error <= max_error, in front of the
    camera), the sample's rays at least the minimum angle apart; the observations it leaves out
    are tried again as further points, up to ``max_points`` per track. Returns a label per
    observation: the point within its track (0, 1, ...) or -1, and per track whether no two of
    its rays were the minimum angle apart (the angle rule, not the inlier rule, left it out)."""
    label = np.full(len(xy), -1, dtype=np.int64)
    narrow = np.ones(len(starts), dtype=np.bool_)
    for t in range(len(starts)):
        s, L = starts[t], counts[t]
        active = np.ones(L, dtype=np.bool_)
        for point in range(max_points):
            idx = np.flatnonzero(active)
            n = len(idx)
            if n < 2:
                break
            total = n * (n - 1) // 2
            step = 1 if total <= max_samples else total // max_samples + 1
            best_count, best_cost = 1, np.inf
            best = np.empty(3)
            # every pair when there are few, else an even stride through them: deterministic
            q = -1
            for a in range(n - 1):
                for b in range(a + 1, n):
                    q += 1
                    if q % step:
                        continue
                    oa, ob = s + idx[a], s + idx[b]
                    X = _two_view_point(P[oa], normalized[oa], P[ob], normalized[ob])
                    if not np.isfinite(X[0]):
                        continue
                    ra = X - centres_obs[oa]
                    rb = X - centres_obs[ob]
                    aa = ra[0] * ra[0] + ra[1] * ra[1] + ra[2] * ra[2]
                    bb = rb[0] * rb[0] + rb[1] * rb[1] + rb[2] * rb[2]
                    cos = (ra[0] * rb[0] + ra[1] * rb[1] + ra[2] * rb[2]) / max(np.sqrt(aa * bb), 1e-300)
                    if cos > min_cos:
                        continue
                    narrow[t] = False
                    count, cost = 0, 0.0
                    for k in range(n):
                        e, depth = _pixel_error(KP[s + idx[k]], X, xy[s + idx[k]])
                        if depth > 0 and e <= max_error:
                            count += 1
                            cost += e
                    if count > best_count or (count == best_count and count >= 2 and cost < best_cost):
                        best_count, best_cost = count, cost
                        best[:] = X
            if best_count < 2:
                break
            for k in range(n):
                e, depth = _pixel_error(KP[s + idx[k]], best, xy[s + idx[k]])
                if depth > 0 and e <= max_error:
                    label[s + idx[k]] = point
                    active[idx[k]] = False
    return label, narrow


def split_tracks(obs_track, obs_image, obs_xy, camera_from_world, K, centres, config) -> tuple[np.ndarray, np.ndarray]:
    """New track per observation (-1: in no point) after the robust two-view initialisation of
    :func:`_split_tracks` (a track whose observations agree on two points becomes two tracks),
    and per old track whether its rays were all too close in angle to triangulate."""
    num_tracks = int(obs_track.max()) + 1 if len(obs_track) else 0
    if not num_tracks:
        return obs_track.copy(), np.zeros(0, dtype=bool)
    order = np.argsort(obs_track, kind="stable")
    counts = np.bincount(obs_track, minlength=num_tracks)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    image = obs_image[order]
    P = np.ascontiguousarray(camera_from_world[image, :3, :])
    KP = np.einsum("oij,ojk->oik", K[image], P)
    normalized = np.einsum("oij,oj->oi", np.linalg.inv(K)[image], np.column_stack([obs_xy[order], np.ones(len(order))]))[:, :2]
    min_cos = np.cos(np.radians(config.min_triangulation_angle_deg))
    label, narrow = _split_tracks(
        starts,
        counts.astype(np.int64),
        P,
        KP,
        np.ascontiguousarray(normalized),
        np.ascontiguousarray(obs_xy[order]),
        np.ascontiguousarray(centres[image]),
        float(config.max_reprojection_px),
        float(min_cos),
        int(config.max_points_per_track),
        int(config.triangulation_samples),
    )
    sub = np.full(len(obs_track), -1, dtype=np.int64)
    sub[order] = label
    kept = sub >= 0
    new = np.full(len(obs_track), -1, dtype=np.int64)
    key = obs_track[kept] * (int(config.max_points_per_track) + 1) + sub[kept]
    _, new[kept] = np.unique(key, return_inverse=True)
    return new, narrow
