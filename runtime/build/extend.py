"""A map extended by new keyframes whose poses are known (issue 29: ``hierloc map update``): the new
keyframes' features, their pairs with the map's keyframes and with each other, matches to the map's
existing points (which extend those tracks) and new points triangulated from the rest; every old
array is kept as it is where nothing new was seen.

The stages are :mod:`hierloc.build.graph`'s tasks on the executors of :mod:`hierloc.build.executors`
(features per image, matching per pair, one tracks task, triangulation per chunk), so ``--workers``,
``--executor`` and ``--work`` mean what they mean for ``map build``. What differs from a build:

* pairs: the ``build.num_pairs`` nearest keyframes of the union (:func:`hierloc.build.pairs.select_pairs`),
  only those with a new keyframe in them; an old keyframe takes part only when its image is there
  (``--map-images``): without it the new keyframes are matched to each other and to the map's
  points (no wide pairs: their depths would need the old keyframes' matches);
* links: a new keyframe's keypoint is an observation of an existing point when the localizer's pose
  had it as an inlier of that point, or when it matches an old keyframe's keypoint that observes the
  point (found by its exact position: the same extractor on the same image gives the same
  keypoints); either way only when the point projects within ``build.max_reprojection_px`` of it
  with the refined pose. Linked keypoints never start new points, so the map holds no duplicates of
  what it already had;
* the rest of the matches make tracks and points as a build does
  (:func:`hierloc.build.triangulation.filter_and_triangulate`);
* old points keep their positions and descriptors (a medoid is not recomputed: "unchanged where
  nothing new was seen" holds for every old row); new points get their medoid descriptor; new
  keyframes' global descriptors are projected with the map's PCA (kept as it is).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..geometry import Camera, invert_pose
from ..log import get_logger
from ..map import Keyframe, Map
from .graph import (
    FeatureSpec,
    Task,
    _load_some,
    _match,
    _run_missing,
    _Stages,
    _triangulate,
    features_task,
    global_arrays,
    result_complete,
    task_key,
    tracks_task,
    write_result,
)

logger = get_logger("update")

LINK_SLACK = 4.0  # the first check of the links to existing points, in build.max_reprojection_px


@dataclass(frozen=True, eq=False)
class NewKeyframe(Keyframe):
    """A keyframe to add (:class:`hierloc.map.Keyframe`: its image, the camera of the original
    image, its refined pose) and the localizer's inliers (working-image pixels in ``link_camera``,
    map point ids)."""

    link_xy: np.ndarray | None = None  # Lx2
    link_point: np.ndarray | None = None  # L
    link_camera: Camera | None = None
    link_points: np.ndarray | None = None  # Lx3: the map points of the inliers (for the scene depth)


def refuse_unsupported(map: Map, where) -> None:
    """Arrays update cannot extend yet: refused with the reason, before any work."""
    if map.has("points_freak"):
        raise ValueError(
            f"{where}: the map has points_freak (an evaluation map, --freak): map update does not describe new points with FREAK"
        )
    if map.has("points_descriptor_scaled"):
        raise ValueError(f"{where}: the map has XFeat's scaled descriptors: map update does not compute them yet")


def _features(
    runner, stages, work: Path, names, paths, cameras, spec, known=None, num_old: int = 0, known_global=None, task=features_task
) -> list:
    """Each image's features file (``features/KEY.npz``, a build's task key); ``known``: name ->
    :class:`hierloc.features.Features` the localization pass extracted at the build's setting:
    their file is written from them (:func:`known_features_task`), nothing extracted again;
    ``known_global``: name -> the raw global descriptor the localization's network computed with the
    map's retrieval model: the network does not run again. The first ``num_old`` (the map's
    keyframes) have their global descriptors in the map already: not computed again."""
    known = known or {}
    known_global = known_global or {}
    files, tasks = [], []
    written = 0
    old_spec = replace(spec, retrieval=False)
    for index, (name, path, camera) in enumerate(zip(names, paths, cameras)):
        image_spec = old_spec if index < num_old else spec
        if path is None:
            files.append(None)
            continue
        try:
            st = os.stat(path)
        except OSError as error:
            raise ValueError(f"{path}: cannot read image of keyframe {name} ({error.strerror or error})") from None
        identity = [str(Path(path).resolve()), st.st_size, st.st_mtime_ns]
        out = work / "features" / f"{task_key('features', name, identity, camera.to_string(), asdict(image_spec))}.npz"
        full = work / "features" / f"{task_key('features', name, identity, camera.to_string(), asdict(spec))}.npz"
        if image_spec is not spec and result_complete(full):  # an earlier round's new keyframe: its file has it all
            out = full
        files.append(out)
        if name in known:
            written += 1
            f = known[name]
            arguments = (str(out), str(path), f.keypoints, f.descriptors, f.camera.to_string(), image_spec, known_global.get(name))
            tasks.append((out, Task(f"features:{name}", known_features_task, arguments)))
            continue
        tasks.append((out, Task(f"features:{name}", task, (str(out), str(path), camera.to_string(), image_spec))))
    _run_missing(runner, stages, "features", [t for _, t in tasks], [o for o, _ in tasks])
    stages.stats["features_from_localization"] = stages.stats.get("features_from_localization", 0) + written
    reused = sum(name in known and name in known_global for name in names[num_old:])
    stages.stats["global_descriptors_from_localization"] = stages.stats.get("global_descriptors_from_localization", 0) + reused
    return files


def known_features_task(out: str, path: str, keypoints, descriptors, camera_text: str, spec, global_descriptor=None) -> None:
    """A features file (what :func:`features_task` writes) from the localization pass's features:
    the local features as they are; the global descriptor, when the map has them, the one the
    localization computed (``global_descriptor``), or the retrieval network run here on the image
    (a task, so on the executors beside the old keyframes' features)."""
    arrays = {"keypoints": keypoints, "descriptors": descriptors, "camera": np.array(camera_text)}
    if spec.retrieval:
        from ..images import read_image

        arrays.update(global_arrays(read_image(Path(path), spec.features.max_image_pixels), spec, global_descriptor))
    write_result(out, **arrays)


def feature_spec(map: Map, profile) -> FeatureSpec:
    """What the update's features tasks compute: the build's local features (:meth:`~hierloc.config.Profile.map_features`),
    and the global descriptor when the map has keyframe descriptors."""
    return FeatureSpec(profile.map_features(), replace(profile.retrieval, threads=1), False, (), map.has("pca_components"))


def session_features(runner, work: Path, frames, camera: Camera, spec: FeatureSpec, stats: dict) -> dict:
    """name -> features file of every frame ``[(name, path)]`` of a session, extracted on the executors
    (in parallel, as a build does) before the session is localized: the localization reads them
    (:class:`hierloc.build.update.FeatureCache`) and the new keyframes' files are these (the same task keys)."""
    stages = _Stages(stats)
    names, paths = [n for n, _ in frames], [Path(p) for _, p in frames]
    files = _features(runner, stages, work, names, paths, [camera] * len(names), spec, task=session_features_task)
    return dict(zip(names, files))


def session_features_task(out: str, path: str, camera_text: str, spec: FeatureSpec) -> None:
    """:func:`hierloc.build.graph.features_task`'s file (no FREAK, no scaled descriptors: update refuses
    those maps) with the keypoints' scales too, for the localizer's :class:`hierloc.features.Features`."""
    from ..features import make_extractor
    from ..images import read_image
    from .graph import _cached

    extractor = _cached("extractor", (spec.features, spec.accelerator), lambda: make_extractor(spec.features, spec.accelerator))
    camera = Camera.from_string(camera_text)
    try:
        image = read_image(Path(path), extractor.config.max_image_pixels)
    except ValueError as error:  # the localization reports the frame's bad image; no features here
        write_result(out, error=np.array(str(error)))
        return
    if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
        write_result(out, error=np.array(f"{image.shape[1]}x{image.shape[0]}, the camera says {camera.width}x{camera.height}"))
        return
    features = extractor(image, camera)  # as the localizer extracts a frame: the whole image, resized by the extractor
    arrays = {"keypoints": features.keypoints, "descriptors": features.descriptors, "camera": np.array(features.camera.to_string())}
    arrays["scales"] = np.asarray(features.scales, np.float32)
    if spec.retrieval:  # as features_task: the global descriptor and the thumbnail
        arrays.update(global_arrays(image, spec))
    write_result(out, **arrays)


def _source_camera(map: Map, k: int, path) -> Camera:
    """An old keyframe's camera at its image's size: the map keeps the working-resolution camera."""
    from ..images import image_size_from_header

    working = map.keyframe_camera_model(k)
    if path is None:
        return working
    with open(path, "rb") as handle:
        size = image_size_from_header(handle.read(65536))
    if size is None:
        raise ValueError(f"{path}: cannot read the image size of keyframe {map.keyframe_names[k]}")
    return working if size == (working.width, working.height) else working.scaled(size[0] / working.width, size[1] / working.height)


def _nearest_keypoints(keypoints: np.ndarray, xy: np.ndarray, tolerance: float) -> np.ndarray:
    """Per row of ``xy``, the index of the nearest keypoint when it is within ``tolerance`` pixels
    (-1: none; ties: the lowest index). Only the keypoints within ``tolerance`` in x are compared
    (sorted by x): not the whole distance matrix (8,000 keypoints x 4,000 rows would be 0.5 GB)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    found = np.full(len(xy), -1, dtype=np.int64)
    if len(xy) == 0 or len(keypoints) == 0:
        return found
    order = np.argsort(keypoints[:, 0], kind="stable")
    x = keypoints[order, 0]
    low = np.searchsorted(x, xy[:, 0] - tolerance, side="left")
    counts = np.searchsorted(x, xy[:, 0] + tolerance, side="right") - low
    row = np.repeat(np.arange(len(xy)), counts)
    if len(row) == 0:
        return found
    within = np.arange(len(row)) - np.repeat(np.cumsum(counts) - counts, counts)
    candidate = order[np.repeat(low, counts) + within]
    d2 = ((xy[row] - keypoints[candidate]) ** 2).sum(axis=1)
    near = d2 <= tolerance * tolerance
    best = np.lexsort((candidate[near], d2[near], row[near]))  # per row: the smallest distance, then the lowest index
    row, candidate = row[near][best], candidate[near][best]
    first = np.ones(len(row), bool)
    first[1:] = row[1:] != row[:-1]
    found[row[first]] = candidate[first]
    return found


def _old_links(map: Map, k: int, keypoints: np.ndarray) -> np.ndarray:
    """An old keyframe's keypoints that observe a map point (by their exact positions)."""
    link = np.full(len(keypoints), -1, dtype=np.int64)
    start, end = int(map.keyframe_obs_indptr[k]), int(map.keyframe_obs_indptr[k + 1])
    found = _nearest_keypoints(keypoints, np.asarray(map.keyframe_obs_xy[start:end], dtype=np.float64), 0.01)
    link[found[found >= 0]] = np.asarray(map.keyframe_obs_point[start:end])[found >= 0]
    return link


def _reprojection(points_xyz, world_from_camera, camera: Camera, xy) -> np.ndarray:
    import cv2

    camera_from_world = invert_pose(world_from_camera)
    rvec, _ = cv2.Rodrigues(camera_from_world[:3, :3])
    local = np.asarray(points_xyz) @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    projected, _ = cv2.projectPoints(np.asarray(points_xyz, np.float64), rvec, camera_from_world[:3, 3], camera.K, camera.distortion)
    error = np.linalg.norm(projected.reshape(-1, 2) - xy, axis=1)
    return np.where(local[:, 2] > 0, error, np.inf)


def refine_on_points(world_from_camera, points_xyz, xy, camera: Camera) -> np.ndarray:
    """world_from_camera refined by Levenberg-Marquardt on the reprojection error of 2D-3D matches
    (``xy`` in the camera's pixels); fewer than 6 matches: unchanged."""
    import cv2

    if len(xy) < 6:
        return world_from_camera
    camera_from_world = invert_pose(world_from_camera)
    rvec, _ = cv2.Rodrigues(camera_from_world[:3, :3])
    tvec = camera_from_world[:3, 3].reshape(3, 1).copy()  # (3,): OpenCV reads it wrongly and diverges
    points = np.asarray(points_xyz, np.float64)
    rvec, tvec = cv2.solvePnPRefineLM(points, np.asarray(xy, np.float64), camera.K, camera.distortion, rvec, tvec)
    refined = np.eye(4)
    refined[:3, :3] = cv2.Rodrigues(rvec)[0]
    refined[:3, 3] = tvec.ravel()
    return invert_pose(refined)


def extend_map(
    map: Map,
    new: list[NewKeyframe],
    profile,
    runner,
    work: Path,
    stats: dict,
    map_images=None,
    known_features=None,
    keyframe_paths=None,
    keyframe_cameras=None,
    known_global=None,
) -> Map:
    """The map with ``new`` keyframes, their links to existing points and their new points.
    ``known_features``: name -> the localization pass's features (see :func:`_features`);
    ``keyframe_paths``: name -> image of old keyframes not in ``map_images`` (an earlier round's),
    ``keyframe_cameras``: name -> the camera of that image (as it was given: the same file key);
    ``known_global``: name -> a new keyframe's raw global descriptor from the localization (its model the map's)."""
    from .pairs import Geometry, select_pairs

    started = time.perf_counter()
    config = profile.build
    old = map.num_keyframes
    names = list(map.keyframe_names) + [k.name for k in new]
    clash = sorted(set(map.keyframe_names) & {k.name for k in new})
    if clash:
        raise ValueError(f"{map.path}: keyframes {clash[:3]} are in the map already (a session added twice?)")
    old_paths = [None] * old
    if map_images is not None:
        old_paths = [Path(map_images) / n if (Path(map_images) / n).is_file() else None for n in map.keyframe_names]
    if keyframe_paths:
        old_paths = [keyframe_paths.get(n, p) for n, p in zip(map.keyframe_names, old_paths)]
    stats["old_keyframes_with_images"] = sum(p is not None for p in old_paths)
    poses = np.concatenate([np.asarray(map.keyframe_world_from_camera), np.stack([k.world_from_camera for k in new])])
    spec = feature_spec(map, profile)
    stages = _Stages(stats)
    # 1. features (new keyframes; old ones with --map-images, only those near a new one)
    pairs = select_pairs(poses, config.num_pairs, config.max_view_angle_deg)
    pairs = pairs[(pairs >= old).any(axis=1)]
    wide = _wide_pairs(map, new, poses, pairs, config)
    stats["pairs_wide"] = int(len(wide))
    pairs = np.concatenate([pairs, wide]).reshape(-1, 2)
    wanted = set(pairs.ravel().tolist())
    paths = [p if i in wanted else None for i, p in enumerate(old_paths)] + [k.path for k in new]
    given = keyframe_cameras or {}
    source_cameras = [given.get(names[k]) or _source_camera(map, k, paths[k]) for k in range(old)] + [k.camera for k in new]
    t0 = time.perf_counter()
    files = _features(runner, stages, work, names, paths, source_cameras, spec, known_features, old, known_global)
    stats["features_s"] = round(time.perf_counter() - t0, 3)
    keypoints, working = {}, []
    for i, f in enumerate(files):
        if f is None:
            working.append(map.keyframe_camera_model(i))
            continue
        data = _load_some(f, ("camera", "keypoints"))
        working.append(Camera.from_string(str(data["camera"])))
        keypoints[i] = data["keypoints"]
    pairs = np.array([p for p in pairs.tolist() if files[p[0]] is not None and files[p[1]] is not None], dtype=np.int64).reshape(-1, 2)
    # 2. matching on the known poses
    t0 = time.perf_counter()
    geometry = Geometry.of(poses, working)
    placeholder = [f if f is not None else Path("none") for f in files]
    match_files = _match(runner, stages, work, pairs, names, placeholder, geometry, config)
    stats.update(pairs=int(len(pairs)), matching_s=round(time.perf_counter() - t0, 3))
    # 3. links to existing points, the rest to new tracks
    links = {i: _old_links(map, i, keypoints[i]) for i in keypoints if i < old}
    for index, kf in enumerate(new):
        i = old + index
        link = np.full(len(keypoints[i]), -1, dtype=np.int64)
        if kf.link_camera is not None and len(kf.link_xy):
            scale = working[i].width / kf.link_camera.width
            found = _nearest_keypoints(keypoints[i], np.asarray(kf.link_xy, np.float64) * scale, 0.5)
            link[found[found >= 0]] = np.asarray(kf.link_point)[found >= 0]
        links[i] = link
    candidates = [(i, np.flatnonzero(links[i] >= 0), links[i][links[i] >= 0]) for i in range(old, len(names))]
    kept_files = []
    for (i, j), path in zip(pairs.tolist(), match_files):
        data = _load_some(path, ("matches", "distances"))
        m, d = data["matches"], data["distances"]
        la, lb = links[i][m[:, 0]], links[j][m[:, 1]]
        free = (la < 0) & (lb < 0)
        for new_side, keypoint, point in ((i, m[:, 0], lb), (j, m[:, 1], la)):
            if new_side >= old:
                mine = (point >= 0) & (links[new_side][keypoint] < 0)
                candidates.append((new_side, keypoint[mine], point[mine]))
        out = work / "update-matches" / f"{task_key('update-matches', path.name, links[i], links[j])}.npz"
        write_result(out, matches=m[free], distances=d[free])
        kept_files.append((int(i), int(j), str(out)))
    # every new keyframe's pose refined on all its links (the localizer's inliers and the matches to
    # old keyframes' points), the links checked again with it, before anything is triangulated: first
    # within LINK_SLACK x the threshold (a localized pose a degree off puts true matches several pixels
    # away), then within it
    for slack in (LINK_SLACK, 1.0, 1.0):
        obs_link = _verified_links(map, candidates, keypoints, working, poses, slack * config.max_reprojection_px, stats)
        for i, (keypoint, point) in obs_link.items():
            poses[i] = refine_on_points(poses[i], np.asarray(map.points_xyz)[point], keypoints[i][keypoint], working[i])
    obs_link = _verified_links(map, candidates, keypoints, working, poses, config.max_reprojection_px, stats)
    geometry = Geometry.of(poses, working)
    # 4-5. tracks and new points
    t0 = time.perf_counter()
    counts = np.array([len(keypoints.get(i, ())) for i in range(len(names))])
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    tracks_dir = work / "tracks" / task_key("update-tracks", offsets, [Path(f).name for _, _, f in kept_files], [p[:2] for p in kept_files])
    geometry_arrays = {"camera_from_world": geometry.camera_from_world, "K": geometry.K, "centres": geometry.centres}
    feature_paths = [str(f) if f is not None else "" for f in files]
    if not (tracks_dir / "done.json").exists():
        runner.run("tracks", [Task("tracks", tracks_task, (str(tracks_dir), offsets, kept_files, feature_paths, geometry_arrays))])
    import json

    summary = json.loads((tracks_dir / "done.json").read_text())
    observations = _triangulate(runner, stages, work, tracks_dir, summary["tracks"], config, stats)
    stats["triangulation_s"] = round(time.perf_counter() - t0, 3)
    observations["points"] = observations["points"] + geometry.origin
    built = _assemble(map, new, names, poses, working, files, obs_link, observations, stats)
    stats["extend_s"] = round(time.perf_counter() - started, 3)
    return built


def _wide_pairs(map: Map, new: list[NewKeyframe], poses: np.ndarray, nearest: np.ndarray, config) -> np.ndarray:
    """Each new keyframe's ``build.num_wide_pairs`` partners (:func:`hierloc.build.pairs.wide_partners`), the
    scene depths from the map's points (an old keyframe: the median depth of the points it observes;
    a new one: of its localization inliers), not from matches as a build must."""
    from .pairs import wide_partners

    if config.num_wide_pairs <= 0:
        return np.zeros((0, 2), np.int64)
    old = map.num_keyframes
    depths = np.full(len(poses), np.nan)
    for k in range(len(poses)):
        points = np.asarray(map.points_xyz)[map.keyframe_points(k)] if k < old else new[k - old].link_points
        if points is not None and len(points):
            local = (points - poses[k][:3, 3]) @ poses[k][:3, :3]
            positive = local[:, 2][local[:, 2] > 0]
            depths[k] = float(np.median(positive)) if len(positive) else np.nan
    known = np.isfinite(depths)
    if not known.any():
        return np.zeros((0, 2), np.int64)
    depths = np.where(known, depths, np.median(depths[known]))
    cameras = [map.keyframe_camera_model(k) for k in range(old)] + [kf.link_camera or kf.camera for kf in new]
    K = np.stack([c.K for c in cameras])
    size = np.array([[c.width, c.height] for c in cameras], dtype=np.float64)
    existing = {tuple(p) for p in np.asarray(nearest).tolist()}
    chosen = set()
    for i in range(old, len(poses)):
        for j in wide_partners(poses, K, size, depths, i, config.num_wide_pairs, config.wide_pair_angle_deg, config.min_view_overlap):
            pair = (min(i, int(j)), max(i, int(j)))
            if pair not in existing:
                chosen.add(pair)
    return np.array(sorted(chosen), dtype=np.int64).reshape(-1, 2)


def _verified_links(map: Map, candidates, keypoints, working, poses, max_px: float, stats: dict) -> dict:
    """Per new keyframe, (keypoints, points) it observes among the existing points: within
    ``max_px`` of the point's projection, one keypoint per point and one point per keypoint."""
    by_keyframe: dict[int, list] = {}
    for i, keypoint, point in candidates:
        if len(keypoint):
            by_keyframe.setdefault(i, []).append((np.asarray(keypoint, np.int64), np.asarray(point, np.int64)))
    result, proposed = {}, 0
    for i, parts in by_keyframe.items():
        keypoint = np.concatenate([p[0] for p in parts])
        point = np.concatenate([p[1] for p in parts])
        proposed += len(point)
        error = _reprojection(np.asarray(map.points_xyz)[point], poses[i], working[i], keypoints[i][keypoint])
        good = error <= max_px
        keypoint, point, error = keypoint[good], point[good], error[good]
        order = np.argsort(error, kind="stable")
        _, first_point = np.unique(point[order], return_index=True)
        order = order[first_point]
        _, first_keypoint = np.unique(keypoint[order], return_index=True)
        order = order[first_keypoint]
        result[i] = (keypoint[order], point[order])
    stats["links_proposed"] = int(proposed)
    stats["links_kept"] = int(sum(len(v[1]) for v in result.values()))
    return result


def _assemble(map: Map, new, names, poses, working, files, obs_link, observations, stats) -> Map:
    from ..localize.match_index import carried_vocabulary
    from ..localize.retrieval import project
    from .graph import gather_observations
    from .triangulation import medoid_ranks

    old_points = map.num_points
    obs_keyframe = [map.observation_keyframes()]
    obs_point = [np.asarray(map.keyframe_obs_point, np.int64)]
    obs_xy = [np.asarray(map.keyframe_obs_xy)]
    with_obs_descriptor = map.has("keyframe_obs_descriptor")
    obs_desc = [np.asarray(map.keyframe_obs_descriptor)] if with_obs_descriptor else []
    # links: observations of existing points by new keyframes
    link_image = np.concatenate([np.full(len(v[0]), i) for i, v in obs_link.items()]) if obs_link else np.zeros(0, np.int64)
    link_keypoint = np.concatenate([v[0] for v in obs_link.values()]) if obs_link else np.zeros(0, np.int64)
    link_point = np.concatenate([v[1] for v in obs_link.values()]) if obs_link else np.zeros(0, np.int64)
    valid_files = [str(f) if f is not None else "" for f in files]
    gathered = gather_observations(valid_files, link_image.astype(np.int64), link_keypoint, ("descriptors", "keypoints"))
    if len(link_point):
        obs_keyframe.append(link_image)
        obs_point.append(link_point)
        obs_xy.append(gathered["keypoints"])
        if with_obs_descriptor:
            obs_desc.append(gathered["descriptors"])
    # new points
    new_obs = gather_observations(valid_files, observations["obs_image"], observations["obs_keypoint"], ("descriptors", "keypoints"))
    num_new = len(observations["points"])
    new_descriptor = np.zeros((0, map.descriptor.dim), map.descriptor.dtype)
    if num_new:
        obs_keyframe.append(observations["obs_image"])
        obs_point.append(observations["obs_track"] + old_points)
        obs_xy.append(new_obs["keypoints"])
        if with_obs_descriptor:
            obs_desc.append(new_obs["descriptors"])
        ranks = medoid_ranks(observations["obs_track"], new_obs["descriptors"], num_new)
        medoid = np.zeros(num_new, dtype=np.int64)
        medoid[observations["obs_track"][ranks == 0]] = np.flatnonzero(ranks == 0)
        new_descriptor = new_obs["descriptors"][medoid]
    cameras = list(map.cameras)
    keyframe_camera = [int(c) for c in np.asarray(map.keyframe_camera)]
    for i in range(map.num_keyframes, len(names)):
        if working[i] not in cameras:
            cameras.append(working[i])
        keyframe_camera.append(cameras.index(working[i]))
    optional = {}
    if map.has("pca_components"):
        added = np.stack([_load_some(files[i], ("global_descriptor",))["global_descriptor"] for i in range(map.num_keyframes, len(names))])
        optional["keyframe_global_descriptors"] = np.concatenate([np.asarray(map.keyframe_global_descriptors), added.astype(np.float32)])
        optional["pca_mean"], optional["pca_components"] = np.asarray(map.pca_mean), np.asarray(map.pca_components)
        projected = project(added.astype(np.float32), np.asarray(map.pca_mean), np.asarray(map.pca_components))
        optional["keyframe_global_pca"] = np.concatenate([np.asarray(map.keyframe_global_pca), projected])
    optional.update(_added_thumbnails(map, [files[i] for i in range(map.num_keyframes, len(names))]))
    optional.update(carried_vocabulary(map, added_descriptors=new_descriptor))
    stats.update(keyframes_added=len(new), points_added=int(num_new), observations_of_existing_points=int(len(link_point)))
    return Map.from_observations(
        keyframe_names=names,
        cameras=cameras,
        keyframe_camera=np.array(keyframe_camera, np.int32),
        keyframe_world_from_camera=poses,
        points_xyz=np.concatenate([np.asarray(map.points_xyz), observations["points"]]),
        points_descriptor=np.concatenate([np.asarray(map.points_descriptor), new_descriptor.astype(map.descriptor.dtype)]),
        obs_keyframe=np.concatenate(obs_keyframe),
        obs_point=np.concatenate(obs_point),
        obs_xy=np.concatenate(obs_xy).astype(np.float32),
        units=map.units,
        metadata={k: v for k, v in map.metadata.items() if k != "thumbnail_descriptor" or "keyframe_thumbnail" in optional},
        obs_descriptor=np.concatenate(obs_desc) if with_obs_descriptor else None,
        descriptor=map.descriptor,
        **optional,
    )


def _added_thumbnails(map, files) -> dict:
    """The map's thumbnail arrays with the new keyframes' thumbnails (from their features files)
    appended; none (the extended map falls back to the network alone) where the map or a file has none."""
    from ..localize.retrieval import thumbnail_arrays_with
    from ..localize.thumbnail import THUMBNAIL_DIM

    if not map.has("keyframe_thumbnail"):
        return {}
    loaded = [_load_some(f, ("thumbnail",)).get("thumbnail") for f in files]
    if any(t is None for t in loaded):
        logger.warning("map update: new keyframes without thumbnails: the map keeps none (hierloc map refit-retrieval --images adds them)")
        return {}
    return thumbnail_arrays_with(map, np.stack(loaded) if loaded else np.zeros((0, THUMBNAIL_DIM), np.float32))
