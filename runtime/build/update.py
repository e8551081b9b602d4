"""``hierloc map update MAP --images DIR --out NEW`` (issue 29): a new session's frames, without
poses, localized against the map by hierloc itself and added to it.

1. The frames (name order) are one camera's stream: :class:`hierloc.stream.tracking.Tracker` around
   :class:`hierloc.localize.localizer.Localizer` (``stream.enabled``; per frame otherwise), so tracking carries
   the session through frames retrieval alone would miss. Every frame's features (the map build's
   setting: the stream's smaller tracking rung is off here) and global descriptor are computed first,
   by the executors' features tasks (:func:`hierloc.build.extend.session_features`, in parallel as a
   build's); the localizer reads them (:mod:`hierloc.build.session_features`), and the new keyframes'
   features files are those files (nothing extracted twice).
2. A frame is confident when it has a pose that the stream calls consistent, or that the next
   frames confirm (a relocalization's first ``stream.confirm - 1`` poses are published unconfirmed;
   they count when the poses after them agree with them by :func:`hierloc.stream.motion.agrees` up to a
   consistent one, or when ``stream.confirm`` agreeing poses in a row each have ``--min-inliers``),
   or that agrees with the motion through this session's keyframes added before (or after) it;
   always with at least ``--min-inliers`` PnP inliers. The confident frames go through the keyframe
   rule (:class:`hierloc.build.keyframes.KeyframeSelector`, ``build.keyframe_min_*``).
3. Each chosen keyframe's pose is refined on its inliers to the map's points (Levenberg-Marquardt,
   ``cv2.solvePnPRefineLM``); :mod:`hierloc.build.extend` adds them to the map (links to existing points,
   new points triangulated); then each is refined again on all its observations that other keyframes
   share (:func:`refine_after_triangulation`, motion only). ``--adjust rounds|end`` (pycolmap): each round, or the
   update, ends with a bundle adjustment of every keyframe and point the session added, the map's own held
   fixed (:mod:`hierloc.build.adjust`).
4. In rounds (``--max-rounds``): the frames not added are localized again in the grown map, which now
   reaches toward them (a round stops ``--stop-after-failures`` frames in a row after its last pose),
   until a round adds none; only the frames near a keyframe added since their last try, in time (within
   ``--stop-after-failures`` frames) or by covisibility (:func:`frames_to_retry`): elsewhere the map
   is what it was, and another try would give the same answer. A session that drives onto new ground grows the map like odometry: its
   poses drift with the rounds (no loop closure; ``hierloc-bench grow`` reports the error per round).
5. The new map is saved atomically to ``--out`` (MAP is only read), its manifest's
   ``metadata.sessions`` gaining this session: the recording, when, the counts (frames, localized,
   added, refused), the rounds, and every frame's decision with its reason and round; frames it
   could not localize are listed by name, never guessed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..geometry import Camera
from ..log import Progress, get_logger
from .session_features import FeatureCache, make_feature_cache

logger = get_logger("update")


@dataclass
class FrameOutcome:
    index: int
    name: str
    path: Path
    stamp: float
    success: bool = False
    consistent: bool | None = None
    confirmed_later: bool = False
    confirmed_by_keyframes: bool = False  # agrees with the motion through the session's keyframes added before
    inliers: int = 0
    reason: str = ""
    world_from_camera: np.ndarray | None = None
    points_2d: np.ndarray | None = None
    points_3d: np.ndarray | None = None
    point_ids: np.ndarray | None = None
    working_camera: Camera | None = None
    decision: str = ""
    detail: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def confident_pose(self) -> bool:
        return self.success and bool(self.consistent or self.confirmed_later or self.confirmed_by_keyframes)


def localize_session(
    map,
    profile,
    frames: list[tuple[str, Path]],
    camera: Camera,
    progress: bool = True,
    cache: FeatureCache | None = None,
    stop_after_failures: int = 0,
    indices: list[int] | None = None,
    min_inliers: int | None = None,
) -> list[FrameOutcome]:
    """Each frame of ``[(name, path)]`` localized in order (a tracked stream when ``stream.enabled``).
    ``cache``: the extractor (features once per frame across calls); ``stop_after_failures``: after
    that many frames in a row not localized (or with fewer than ``min_inliers``), the rest are left out of the result (0: never), for
    a caller that localizes them again once the map has grown toward them; ``indices``: the frames'
    places in the whole session (their stamps when names carry no time; default 0, 1, ...);
    ``min_inliers``: an update's floor, for :func:`confirm_chains`."""
    from ..formats.inputs import query_image
    from ..images import read_image
    from ..localize.localizer import Localizer
    from ..localize.retrieval import GlobalDescriptorModel
    from ..stream.tracking import Tracker, stream_stamp

    localizer = Localizer(map, profile, extractor=cache)  # refuses a prior that cannot run, with the reason
    if cache is not None:  # the check Localizer makes of its own extractor
        from ..localize.compat import check_map_descriptors

        check_map_descriptors(map, profile, localizer._descriptor_space())
    if cache is not None and isinstance(getattr(localizer.prior_source, "model", None), GlobalDescriptorModel):
        localizer.prior_source.model = cache.cached_model(localizer.prior_source.model)  # once per image across rounds
    tracker = Tracker(localizer) if profile.stream.enabled else None
    interval = float(profile.stream.frame_interval_s)
    outcomes = []
    failures = 0
    bar = Progress(len(frames), "localize", progress)
    try:
        for position, (name, path) in enumerate(frames):
            index = indices[position] if indices is not None else position
            if stop_after_failures and failures >= stop_after_failures:
                break
            outcome = FrameOutcome(index, name, Path(path), stream_stamp(name, index, interval))
            outcomes.append(outcome)
            failures += 1
            bar.update()
            if cache is not None:
                cache.frame = name
            try:
                image = read_image(path, profile.features.max_image_pixels)
            except ValueError as error:
                outcome.reason = f"bad image: {error}"
                continue
            if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
                outcome.reason = f"bad image: {image.shape[1]}x{image.shape[0]}, the camera says {camera.width}x{camera.height}"
                continue
            if cache is not None:  # the image as the localizer takes it, known by its digest before the prior's thread runs
                image = query_image(image, profile.features.max_image_pixels)
                cache.note(name, image)
            result = tracker.localize(image, camera, stamp=outcome.stamp) if tracker else localizer.localize(image, camera)
            outcome.success, outcome.reason, outcome.inliers = bool(result.success), result.reason, int(result.num_inliers)
            outcome.consistent = result.consistent if tracker else True
            if result.success and result.num_inliers >= (min_inliers or 0):  # a pose an update could add
                failures = 0
            if result.success:
                outcome.world_from_camera = np.asarray(result.world_from_camera, dtype=np.float64)
                outcome.points_2d, outcome.points_3d = result.inlier_points_2d, result.inlier_points_3d
                outcome.point_ids, outcome.working_camera = result.inlier_point_ids, result.working_camera
            # the keyframes it was searched in: a later round tries it again when new keyframes are covisible with them
            searched = [np.asarray(f, np.int64).ravel() for f in (result.prior_frames, result.place_frames) if f is not None]
            outcome.extra["searched"] = np.unique(np.concatenate(searched)) if searched else np.zeros(0, np.int64)
    finally:
        localizer.close()
        if cache is not None:
            cache.frame = None
    confirm_chains(outcomes, profile.stream, min_inliers)
    return outcomes


def confirm_chains(outcomes: list[FrameOutcome], config, min_inliers: int | None = None) -> None:
    """Unconfirmed poses that the following poses agree with, up to a consistent one: a
    relocalization the stream confirmed a few frames later (``confirmed_later``). With
    ``min_inliers`` (an update), also a chain of ``stream.confirm`` poses in a row, each with that
    many inliers and each agreeing with the motion of the ones before it: the stream's confirmation
    of a relocalization, which its tracked poses' own inlier floor (``stream.min_inliers``) can keep
    from ever publishing where the map is thin."""
    from ..stream.motion import StampedPose, agrees

    need = max(int(config.confirm), 1)
    for start, outcome in enumerate(outcomes):
        if not outcome.success or outcome.consistent:
            continue
        chain = [StampedPose(outcome.stamp, outcome.world_from_camera)]
        strong = [outcome] if min_inliers is not None and outcome.inliers >= min_inliers else []
        for later in outcomes[start + 1 : start + 1 + need]:
            if not later.success or not agrees(later.world_from_camera, later.stamp, chain[-2:], config)[0]:
                break
            if later.consistent:
                outcome.confirmed_later = True
                break
            chain.append(StampedPose(later.stamp, later.world_from_camera))
            if strong and later.inliers >= min_inliers:
                strong.append(later)
            else:
                strong = []
            if len(strong) >= need:
                for o in strong:
                    o.confirmed_later = True
                break


def confirm_by_keyframes(outcomes: list[FrameOutcome], added: list[FrameOutcome], config, min_inliers: int) -> None:
    """A pose the stream left unconfirmed (a relocalization whose chain broke, the start of a round)
    is confirmed when it agrees (:func:`hierloc.stream.motion.agrees`, the stream's own test) with the
    motion through the two keyframes of this session added before it in time, or the two after it
    (time reversed), the nearer of them at most ``stream.confirm`` frame intervals away."""
    from ..stream.motion import StampedPose, agrees

    if len(added) < 2:
        return
    ordered = sorted(added, key=lambda o: o.stamp)
    stamps = np.array([o.stamp for o in ordered])
    reach = max(int(config.confirm), 1) * float(config.frame_interval_s)
    for o in outcomes:
        if not o.success or o.confident_pose or o.inliers < min_inliers:
            continue
        at = int(np.searchsorted(stamps, o.stamp))
        sides = []
        if at >= 2 and o.stamp - stamps[at - 1] <= reach:
            sides.append(([StampedPose(k.stamp, k.world_from_camera) for k in ordered[at - 2 : at]], o.stamp))
        if at + 2 <= len(ordered) and stamps[at] - o.stamp <= reach:
            after = ordered[at : at + 2][::-1]
            sides.append(([StampedPose(-k.stamp, k.world_from_camera) for k in after], -o.stamp))
        for history, stamp in sides:
            if agrees(o.world_from_camera, stamp, history, config)[0]:
                o.confirmed_by_keyframes = True
                break


def frames_to_retry(pending, last_try: dict, tried_at: dict, grown, first_new: int, added, reach: int) -> list[int]:
    """The ``pending`` frames (session indices) worth localizing in ``grown`` now: those never tried,
    and those near a keyframe added since their last try (``tried_at``: the map's keyframe count
    then; ``last_try``: their :class:`FrameOutcome`), in time (at most ``reach`` frames apart in the
    session; ``reach`` 0: any) or by covisibility (the new keyframe shares points with a keyframe the
    frame was searched in). The map is unchanged elsewhere: another try would give the same answer.
    ``added``: this session's keyframes so far, keyframe ``first_new + j`` of ``grown`` being ``added[j]``."""
    from ..stream.lookout import covisible_frames

    covisible: dict[int, np.ndarray] = {}

    def covisible_with(k: int) -> np.ndarray:  # the keyframes sharing a point with keyframe k (k too)
        if k not in covisible:
            covisible[k] = covisible_frames(grown, grown.keyframe_points(k), grown.num_keyframes)
        return covisible[k]

    retry = []
    for i in pending:
        if i not in tried_at:
            retry.append(i)
            continue
        since = range(tried_at[i], grown.num_keyframes)  # the keyframes added since its last try
        searched = last_try[i].extra.get("searched", np.zeros(0, np.int64)) if i in last_try else np.zeros(0, np.int64)
        for k in since:
            near = not reach or abs(added[k - first_new].index - i) <= reach
            if near or np.isin(covisible_with(k), searched).any():
                retry.append(i)
                break
    return retry


def choose_keyframes(outcomes: list[FrameOutcome], build_config, min_inliers: int):
    """The keyframe rule over the confident frames; every frame gets its decision and reason."""
    from .keyframes import KeyframeSelector

    selector = KeyframeSelector.from_config(build_config)
    chosen = []
    for o in outcomes:
        if not o.success:
            o.decision, o.detail = "not localized", o.reason
        elif not o.confident_pose:
            o.decision, o.detail = "unconfirmed", "a pose the stream did not confirm"
        elif o.inliers < min_inliers:
            o.decision, o.detail = "few inliers", f"{o.inliers} < --min-inliers {min_inliers}"
        elif selector.consider(o.index, o.name, o.stamp, o.world_from_camera):
            decision = selector.decisions[-1]
            o.decision, o.detail = "added", decision.decision
            chosen.append(o)
            continue
        else:
            o.decision, o.detail = "near", selector.decisions[-1].detail
            continue
        selector.skip(o.index, o.name, o.stamp, o.decision, o.detail)
    return chosen


def refine_pose(outcome: FrameOutcome) -> np.ndarray:
    """world_from_camera refined on the pose's inliers (Levenberg-Marquardt on the reprojection error)."""
    from .extend import refine_on_points

    if outcome.working_camera is None or outcome.points_2d is None:
        return outcome.world_from_camera
    return refine_on_points(outcome.world_from_camera, outcome.points_3d, outcome.points_2d, outcome.working_camera)


def refine_after_triangulation(built, first: int) -> int:
    """Keyframes ``first..`` of ``built`` refined (motion only, Levenberg-Marquardt) on all their
    observations once their new points are triangulated: the existing points and the new ones that
    other keyframes see too; a pose is kept only when its median reprojection error does not grow.
    Returns how many poses changed."""
    from .extend import _reprojection, refine_on_points

    poses = np.array(built.keyframe_world_from_camera)
    lengths = np.diff(np.asarray(built.point_obs_indptr))
    changed = 0
    for k in range(first, built.num_keyframes):
        start, end = int(built.keyframe_obs_indptr[k]), int(built.keyframe_obs_indptr[k + 1])
        point = np.asarray(built.keyframe_obs_point[start:end], np.int64)
        shared = lengths[point] >= 2
        point, xy = point[shared], np.asarray(built.keyframe_obs_xy[start:end], np.float64)[shared]
        if len(point) < 6:
            continue
        camera, xyz = built.keyframe_camera_model(k), np.asarray(built.points_xyz)[point]
        refined = refine_on_points(poses[k], xyz, xy, camera)
        if np.median(_reprojection(xyz, refined, camera, xy)) <= np.median(_reprojection(xyz, poses[k], camera, xy)):
            changed += int(not np.allclose(refined, poses[k]))
            poses[k] = refined
    built.arrays["keyframe_world_from_camera"] = poses
    return changed


def session_record(source: str, outcomes: list[FrameOutcome], chosen, stats: dict) -> dict:
    """What the manifest keeps of a session (``metadata.sessions[-1]``)."""
    refused: dict[str, int] = {}
    for o in outcomes:
        if o.decision not in ("added", "near"):
            refused[o.decision] = refused.get(o.decision, 0) + 1
    return {
        "source": source,
        "when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "frames": len(outcomes),
        "localized": sum(o.success for o in outcomes),
        "confident": sum(o.confident_pose for o in outcomes),
        "added": len(chosen),
        "refused": refused,
        "not_localized": [o.name for o in outcomes if not o.success],
        "stats": {k: v for k, v in stats.items() if isinstance(v, (int, float, str))},
        "frame": {
            "name": [o.name for o in outcomes],
            "decision": [o.decision for o in outcomes],
            "detail": [o.detail for o in outcomes],
            "round": [int(o.extra.get("round", 0)) for o in outcomes],  # the round that added it (0: not added)
        },
    }


def update_map(
    map,
    frames,
    camera: Camera,
    profile,
    source: str,
    min_inliers: int = 50,
    map_images=None,
    workers: int | None = 1,
    executor="local",
    work_dir=None,
    ray_address=None,
    progress: bool = True,
    max_rounds: int = 20,
    stop_after_failures: int = 10,
    adjust: str = "off",
):
    """(new Map, outcomes, stats): ``frames`` ``[(name, path)]`` localized in ``map`` and added.

    In rounds: the frames not added yet are localized in the map as it has grown so far (the first
    round goes through the whole session; a later one stops ``stop_after_failures`` frames in a row
    after the last pose that could be added: those are beyond the map's
    reach until it grows toward them), the confident ones added; until a round adds none, or
    ``max_rounds``. The localizer's features are kept per frame (:class:`FeatureCache`): no frame's
    local features are extracted twice, across rounds or for the map. ``adjust``: ``rounds`` (after each
    round) or ``end`` (once), a bundle adjustment of what the session added
    (:func:`hierloc.build.adjust.adjust_session`, pycolmap); ``off``: none."""
    import tempfile

    from .executors import Executor, make_executor
    from .extend import feature_spec, refuse_unsupported, session_features

    started = time.perf_counter()
    refuse_unsupported(map, map.path)
    _check_request(map, frames, max_rounds, adjust)
    _check_prior(map, profile)
    if adjust != "off":
        from .adjust import adjust_session
    # the features at the build's setting (a smaller tracking rung or a rich frame's cap: a second extraction); no re-rank (at the map's
    # frontier it put the keyframes just added first: tum_rpy_split, no map images, 74 -> 90 of 90 frames added)
    profile = profile.replace(stream={"resize_max": 0, "max_keypoints": 0}, retrieval={"rerank": "none"}, features={"rich_inliers": 0})
    cache = make_feature_cache(profile)
    own = not isinstance(executor, Executor)
    runner = make_executor(executor, workers, ray_address, progress=progress) if own else executor
    stats: dict = {"frames": len(frames), "localize_s": 0.0, "extend_s": 0.0}
    final: dict[int, FrameOutcome] = {}
    added: list[FrameOutcome] = []
    paths = {name: Path(path) for name, path in frames}
    rounds = []
    grown = map
    try:
        with tempfile.TemporaryDirectory(prefix="hierloc-update-") as temporary:
            work = Path(work_dir) if work_dir is not None else Path(temporary)
            work.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            # every frame's features (and global descriptor) on the executors first, in parallel as a build's
            spec = feature_spec(map, profile)
            prefetch: dict = {}
            files = session_features(runner, work, frames, camera, spec, prefetch)
            cache.preload(files, _files_model_sha256(map) if spec.retrieval else None)
            stats["session_features_s"] = round(time.perf_counter() - t0, 3)
            stats["session_features_extracted"] = prefetch.get("tasks_features", 0) - prefetch.get("tasks_features_reused", 0)
            full_pass = False  # the next round goes to the end of the session (the last one stopped early, adding none)
            tried_at: dict[int, int] = {}  # frame -> the map's keyframe count when it was last localized
            for round_index in range(max_rounds):
                done = {o.index for o in added}
                pending = [i for i in range(len(frames)) if i not in done]
                changed = frames_to_retry(pending, final, tried_at, grown, map.num_keyframes, added, stop_after_failures)
                if not changed:
                    break
                t0 = time.perf_counter()
                last = round_index == max_rounds - 1
                stop = 0 if round_index == 0 or last or full_pass else stop_after_failures  # the first round: all the map can give
                todo = [frames[i] for i in changed]
                outcomes = localize_session(grown, profile, todo, camera, progress, cache, stop, changed, min_inliers)
                localize_s = time.perf_counter() - t0
                final.update({o.index: o for o in outcomes})
                tried_at.update({o.index: grown.num_keyframes for o in outcomes})
                confirm_by_keyframes(outcomes, added, profile.stream, min_inliers)
                chosen = choose_keyframes(outcomes, profile.build, min_inliers)
                record = {"round": round_index + 1, "localized": len(outcomes), "added": len(chosen), "localize_s": round(localize_s, 3)}
                record["unchanged"] = len(pending) - len(changed)  # not localized again: nothing near them was added
                rounds.append(record)
                stats["localize_s"] += localize_s
                full_pass = False
                if not chosen:
                    if len(outcomes) < len(changed) and not last:  # stopped early: the rest once more, to the end
                        full_pass = True
                        continue
                    break
                for o in chosen:
                    o.extra["round"] = round_index + 1
                t0 = time.perf_counter()
                grown = _extend(grown, chosen, camera, profile, runner, work, stats, map_images, cache, paths, added)
                record["extend_s"] = round(time.perf_counter() - t0, 3)
                if adjust == "rounds":
                    grown, record["adjust"] = adjust_session(grown, map, added + chosen, profile.build, stats)
                stats["extend_s"] += record["extend_s"]
                added.extend(chosen)
    finally:
        if own:
            runner.close()
    if adjust == "end" and added:  # once, over the whole session: kept with the last round that added
        grown, next(r for r in reversed(rounds) if r["added"])["adjust"] = adjust_session(grown, map, added, profile.build, stats)
    if not added:
        outcomes = [final[i] for i in sorted(final)]
        raise ValueError(f"map update: no frame of {source} was localized confidently in {map.path} ({_refusals(outcomes)})")
    outcomes = [final.get(i) or FrameOutcome(i, n, Path(p), 0.0, reason="not reached") for i, (n, p) in enumerate(frames)]
    for o in outcomes:
        if not o.decision:
            o.decision, o.detail = "not localized", o.reason
    stats.update(rounds=len(rounds), features_extracted=cache.extracted + stats["session_features_extracted"], adjusted=adjust)
    stats.update(features_read=cache.loaded, global_descriptors_computed=cache.networked)
    stats.update(localize_s=round(stats["localize_s"], 3), extend_s=round(stats["extend_s"], 3))
    stats["update_time_s"] = round(time.perf_counter() - started, 3)
    sessions = list(map.metadata.get("sessions") or [])
    sessions.append(session_record(source, outcomes, added, stats) | {"rounds": rounds})
    grown.metadata["sessions"] = sessions
    return grown, outcomes, stats


def _check_request(map, frames, max_rounds: int, adjust: str) -> None:
    """Refuse what cannot be done before any work (ValueError naming the problem)."""
    if adjust not in ("off", "rounds", "end"):
        raise ValueError(f"map update: adjust must be off, rounds or end, got {adjust!r}")
    if adjust != "off":  # pycolmap is an offline extra
        from .adjust import import_pycolmap

        import_pycolmap()
    if not frames:
        raise ValueError("map update: no frames")
    if max_rounds < 1:
        raise ValueError(f"map update: max_rounds must be >= 1, got {max_rounds}")
    clash = sorted(set(map.keyframe_names) & {name for name, _ in frames})
    if clash:  # a session added twice, or images named as the map's
        raise ValueError(
            f"{map.path}: keyframes {clash[:3]} are in the map already (a session added twice? another recording's names: --prefix)"
        )


def _check_prior(map, profile) -> None:
    """The localizer's prior must run on the map, asked before the session's features (minutes for a long
    session), not after them."""
    from ..localize.localizer import profile_prior_source

    source = profile_prior_source(map, profile)
    close = getattr(source, "close", None)
    if close is not None:
        close()


def _files_model_sha256(map) -> str | None:
    """The graph whose descriptors the features tasks compute (the profile's model, as a build's) when
    the localizer's prior runs it too: the map has no graph of its own (else its own runs)."""
    from ..localize.retrieval import MAP_GRAPH

    return None if map.has(MAP_GRAPH) else (map.metadata.get("global_descriptor") or {}).get("sha256")


def _extend(grown, chosen, camera, profile, runner, work, stats, map_images, cache, paths, added):
    """``grown`` with the ``chosen`` frames: their poses refined on their inliers, their features the
    localization's (``cache``), the earlier rounds' keyframes' images known by name (``paths``)."""
    from .extend import NewKeyframe, extend_map

    new = []
    for o in chosen:
        refined = refine_pose(o)
        o.extra["refined_shift"] = float(np.linalg.norm(refined[:3, 3] - o.world_from_camera[:3, 3]))
        links = {"link_xy": o.points_2d, "link_point": o.point_ids, "link_camera": o.working_camera, "link_points": o.points_3d}
        new.append(NewKeyframe(o.name, o.path, camera, refined, o.stamp, **links))
    known = {o.name: cache.features[o.name] for o in chosen if o.name in cache.features}
    # the localization's global descriptors, when its network is the one the map's descriptors come from
    sha256 = (grown.metadata.get("global_descriptor") or {}).get("sha256")
    known_global = {o.name: cache.global_descriptor(o.name, sha256) for o in chosen}
    known_global = {name: d for name, d in known_global.items() if d is not None}
    earlier = {o.name: paths[o.name] for o in added}
    round_stats: dict = {}
    cameras = {o.name: camera for o in added}
    built = extend_map(grown, new, profile, runner, work, round_stats, map_images, known, earlier, cameras, known_global)
    round_stats["refined_after_triangulation"] = refine_after_triangulation(built, grown.num_keyframes)
    for k, o in enumerate(chosen):  # the next round's neighbour checks use the poses the map keeps
        o.world_from_camera = np.array(built.keyframe_world_from_camera[grown.num_keyframes + k])
    for key, value in round_stats.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key != "extend_s":
            stats[key] = round(stats.get(key, 0) + value, 3)
    return built


def _refusals(outcomes) -> str:
    counts: dict[str, int] = {}
    for o in outcomes:
        counts[o.decision] = counts.get(o.decision, 0) + 1
    decided = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))
    reasons = common_reasons(outcomes)
    return f"{decided}; {reasons}" if reasons else decided


def common_reasons(outcomes, top: int = 3) -> str:
    """The commonest reasons frames were not localized, with their counts (``bad image: 1226x370, the
    camera says 640x193: 160 frames``): a refusal that names the frames' problem, not only their number."""
    from collections import Counter

    counts = Counter(o.reason or "no reason given" for o in outcomes if not o.success)
    return "; ".join(f"{reason}: {n} frame{'s' * (n != 1)}" for reason, n in counts.most_common(top))


# --- the verb ------------------------------------------------------------------------------------
