"""``hierloc map prune MAP --images DIR --out NEW`` (issue 29): retiring what changed, so that a map's
size stays bounded as sessions accumulate.

1. A later session's frames are localized in MAP (:func:`hierloc.build.update.localize_session`); for each
   confident frame (as ``map update`` judges it) the map points it should have seen are those of the
   ``FRUSTUM_KEYFRAMES`` keyframes nearest to its pose that project inside its image, in front of it;
   the points among its PnP inliers were matched.
2. A point seen in the frustum of at least ``--min-views`` localized frames and matched by none is
   dropped (the world changed there, or the point was never reliable); a point matched even once is kept.
3. With ``--redundant F`` (> 0), a keyframe is dropped when at least F of its points are observed by
   at least ``REDUNDANT_OBSERVERS`` other keyframes still in the map (ORB-SLAM's keyframe culling),
   one keyframe at a time in index order; points left with fewer than two observations go with it.
4. MAP is only read; NEW is saved atomically with ``metadata.prunes`` (the session, the counts, the
   keyframes dropped by name).
"""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np

from ..log import get_logger

logger = get_logger("prune")

FRUSTUM_KEYFRAMES = 10  # the keyframes nearest to a localized frame whose points it should see
REDUNDANT_OBSERVERS = 3  # other keyframes that must observe a point for it to count as redundant


def view_counts(map, outcomes, min_inliers: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Per point: localized frames that had it in view, frames that matched it; and the frames used."""
    from ..geometry import invert_pose
    from ..stream.lookout import nearest_keyframes

    in_view = np.zeros(map.num_points, np.int64)
    matched = np.zeros(map.num_points, np.int64)
    used = 0
    xyz = np.asarray(map.points_xyz)
    for o in outcomes:
        if not (o.confident_pose and o.inliers >= min_inliers and o.working_camera is not None):
            continue
        used += 1
        near = nearest_keyframes(map, o.world_from_camera, FRUSTUM_KEYFRAMES)
        candidates = np.unique(np.concatenate([map.keyframe_points(int(k)) for k in near])) if len(near) else np.zeros(0, np.int64)
        camera = o.working_camera
        camera_from_world = invert_pose(o.world_from_camera)
        local = xyz[candidates] @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
        front = local[:, 2] > 0
        uv = local[front, :2] / local[front, 2:3] @ camera.K[:2, :2].T + camera.K[:2, 2]
        inside = (uv >= 0).all(axis=1) & (uv[:, 0] < camera.width) & (uv[:, 1] < camera.height)
        in_view[candidates[front][inside]] += 1
        if o.point_ids is not None:
            matched[np.unique(np.asarray(o.point_ids, np.int64))] += 1
    return in_view, matched, used


def redundant_keyframes(map, keep_point: np.ndarray, fraction: float) -> list[int]:
    """Keyframes whose points (those kept) are at least ``fraction`` observed by REDUNDANT_OBSERVERS
    other remaining keyframes, dropped one at a time in index order."""
    if fraction <= 0:
        return []
    indptr = np.asarray(map.point_obs_indptr)
    observers = np.diff(indptr).astype(np.int64)  # remaining keyframes observing each point
    dropped = []
    for k in range(map.num_keyframes):
        points = np.asarray(map.keyframe_points(k))
        points = points[keep_point[points]]
        if len(points) == 0:
            continue
        if np.mean(observers[points] - 1 >= REDUNDANT_OBSERVERS) >= fraction:
            dropped.append(k)
            observers[points] -= 1
    return dropped


def prune_map(map, outcomes, min_views: int = 5, redundant: float = 0.0, min_inliers: int = 50, source: str = ""):
    """(pruned Map, report). A session none of whose frames was localized confidently with ``min_inliers``
    judges no point: refused (ValueError), unless ``redundant`` asks for the keyframe culling alone, which
    needs no session; an unchanged map written as a pruned one would pass for a success."""
    in_view, matched, used = view_counts(map, outcomes, min_inliers)
    if used == 0 and redundant <= 0:
        from .update import common_reasons

        reasons = common_reasons(outcomes)
        raise ValueError(
            f"map prune: no frame of {source or 'the session'} ({len(outcomes)} frames) was localized confidently in "
            f"{map.path} with {min_inliers} inliers: nothing to judge its points by (no map written)"
            + (f"; not localized: {reasons}" if reasons else "")
        )
    stale = (in_view >= min_views) & (matched == 0)
    keep_point = ~stale
    dropped_keyframes = redundant_keyframes(map, keep_point, redundant)
    keep_keyframe = np.ones(map.num_keyframes, bool)
    keep_keyframe[dropped_keyframes] = False
    if not keep_keyframe.any():
        raise ValueError("map prune: every keyframe would go (lower --redundant)")
    obs_keyframe = map.observation_keyframes()
    obs_point = np.asarray(map.keyframe_obs_point, np.int64)
    keep_obs = keep_point[obs_point] & keep_keyframe[obs_keyframe]
    # a point needs two observations to stay a point
    keep_point &= np.bincount(obs_point[keep_obs], minlength=map.num_points) >= 2
    keep_obs &= keep_point[obs_point]
    pruned = subset_map(map, keep_keyframe, keep_point, keep_obs)
    report = {
        "source": source,
        "when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "frames": len(outcomes),
        "frames_used": used,
        "min_views": min_views,
        "redundant": redundant,
        "points_in_view_never_matched": int(stale.sum()),
        "points_matched": int((matched > 0).sum()),
        "points_dropped": int(map.num_points - pruned.num_points),
        "keyframes_dropped": [map.keyframe_names[k] for k in dropped_keyframes],
        "points": pruned.num_points,
        "keyframes": pruned.num_keyframes,
    }
    pruned.metadata["prunes"] = list(map.metadata.get("prunes") or []) + [report]
    return pruned, report, np.flatnonzero(keep_point)


def subset_map(map, keep_keyframe: np.ndarray, keep_point: np.ndarray, keep_obs: np.ndarray):
    """The map with only these keyframes, points and observations (keyframe-major order), renumbered."""
    from ..localize.match_index import carried_vocabulary
    from ..map import Map

    new_keyframe = np.cumsum(keep_keyframe) - 1
    new_point = np.cumsum(keep_point) - 1
    obs_keyframe = map.observation_keyframes()
    obs_point = np.asarray(map.keyframe_obs_point, np.int64)
    optional = {}
    for name in ("keyframe_global_descriptors", "keyframe_global_pca", "keyframe_thumbnail", "keyframe_thumbnail_pca"):
        if map.has(name):
            optional[name] = np.asarray(map.arrays[name])[keep_keyframe]
    for name in ("pca_mean", "pca_components", "thumbnail_pca_mean", "thumbnail_pca_components"):
        if map.has(name):
            optional[name] = np.asarray(map.arrays[name])
    optional.update(carried_vocabulary(map, keep_point=keep_point))
    if map.has("points_freak"):
        optional["points_freak"] = np.asarray(map.points_freak)[keep_point]
    if map.has("points_descriptor_scaled"):
        optional["points_descriptor_scaled"] = np.asarray(map.points_descriptor_scaled)[:, keep_point]
    used_cameras = np.unique(np.asarray(map.keyframe_camera)[keep_keyframe])
    camera_index = np.full(len(map.cameras), -1, np.int64)
    camera_index[used_cameras] = np.arange(len(used_cameras))
    return Map.from_observations(
        keyframe_names=[n for n, keep in zip(map.keyframe_names, keep_keyframe) if keep],
        cameras=[map.cameras[int(c)] for c in used_cameras],
        keyframe_camera=camera_index[np.asarray(map.keyframe_camera)[keep_keyframe]].astype(np.int32),
        keyframe_world_from_camera=np.asarray(map.keyframe_world_from_camera)[keep_keyframe],
        points_xyz=np.asarray(map.points_xyz)[keep_point],
        points_descriptor=np.asarray(map.points_descriptor)[keep_point],
        obs_keyframe=new_keyframe[obs_keyframe[keep_obs]],
        obs_point=new_point[obs_point[keep_obs]],
        obs_xy=np.asarray(map.keyframe_obs_xy)[keep_obs],
        units=map.units,
        metadata=dict(map.metadata),
        obs_descriptor=np.asarray(map.keyframe_obs_descriptor)[keep_obs] if map.has("keyframe_obs_descriptor") else None,
        descriptor=map.descriptor,
        **optional,
    )


# --- the verb ------------------------------------------------------------------------------------
def add_prune_verb(map_verbs) -> None:
    p = map_verbs.add_parser("prune", help="drop points a later session saw in view but never matched, and redundant keyframes")
    p.add_argument("map", help="the map to prune (only read)")
    p.add_argument("--images", required=True, help="a later session's images, localized in name order")
    p.add_argument("--camera", default=None, help='"PINHOLE W H fx fy cx cy" of every image')
    p.add_argument("--calibration", default=None, help="OpenCV or ROS YAML calibration instead of --camera")
    p.add_argument("--out", required=True, help="the pruned map's directory")
    p.add_argument("--profile", default="default", help="profile name or YAML path")
    p.add_argument("--prior", default=None, choices=["retrieval", "all"], help="the prior source (default: the profile's)")
    p.add_argument("--no-stream", action="store_true", help="localize each frame alone (views that are not a sequence)")
    p.add_argument(
        "--min-views", type=int, default=5, help="a point in view of this many localized frames and never matched goes (default 5)"
    )
    p.add_argument("--min-inliers", type=int, default=50, help="frames localized with fewer PnP inliers are not used (default 50)")
    p.add_argument(
        "--redundant", type=float, default=0.0, help="drop keyframes whose points are this share seen by 3 other keyframes (0: keep all)"
    )
    p.set_defaults(func=cmd_map_prune)


def cmd_map_prune(args) -> int:
    from pathlib import Path

    from ..formats.intrinsics import camera_from_args
    from ..map import Map, check_can_save
    from ..stream.replay import list_images, replay_profile
    from .update import localize_session

    if args.min_views < 1 or args.min_inliers < 4 or not 0 <= args.redundant <= 1:
        raise ValueError("--min-views must be >= 1, --min-inliers >= 4 and --redundant within 0..1")
    if not args.camera and not args.calibration:
        raise ValueError('map prune: give the intrinsics: --camera "PINHOLE W H fx fy cx cy" or --calibration FILE')
    if Path(args.out).resolve() == Path(args.map).resolve():
        raise ValueError(f"map prune: --out {args.out} is the map itself (MAP is never changed: give a new folder)")
    check_can_save(args.out)
    images = Path(args.images)
    if not images.is_dir() or not list_images(images):
        raise ValueError(f"{images}: not a folder of images")
    camera = camera_from_args(args.camera, args.calibration)
    base = Map.load(args.map)
    profile = replay_profile(args.profile, args.prior, None)
    if args.no_stream:
        profile = profile.replace(stream={"enabled": False})
    outcomes = localize_session(base, profile, [(n, images / n) for n in list_images(images)], camera)
    pruned, report, _ = prune_map(base, outcomes, args.min_views, args.redundant, args.min_inliers, str(images))
    pruned.save(args.out)
    print(f"map written to {args.out}")
    print(
        f"  frames used: {report['frames_used']} of {report['frames']}, points: {pruned.num_points} ({base.num_points} before; "
        f"{report['points_in_view_never_matched']} in view never matched), keyframes dropped: {len(report['keyframes_dropped'])}"
    )
    return 0
