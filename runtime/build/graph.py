"""Map building as a task graph (issue 22): the stages of :func:`hierloc.build.builder.build_map` as pure
task functions that any executor (:mod:`hierloc.build.executors`: in-process, a local process pool, Ray)
runs, each writing its result into a work directory, and a short driver.

Stages (tasks in brackets; a task's name says what it works on):

1. ``features`` [one per image, ``features:NAME``]: local features at the working resolution,
   FREAK, XFeat's scaled descriptors and the global descriptor; the task reads the image itself;
2. ``match`` [one per pair, ``match:NAME_A|NAME_B``]: the nearest pairs (kNN by camera centre among
   overlapping view directions, :func:`hierloc.build.pairs.select_pairs`), ratio + mutual matching and the
   epipolar check; each nearest pair also gives its matches' inverse depths;
3. ``wide-pairs`` [per block of keyframes]: each keyframe's scene depth (the median over its
   pairs) picks the wide pairs (:func:`hierloc.build.pairs.select_wide_pairs`), which ``match`` then matches;
4. ``tracks`` [one task]: union-find over every verified match (serial: it is cheap, see
   ``tracks_s`` in the stats); the observations' undistorted keypoints, in track order;
5. ``triangulate`` [per chunk of ``TRACKS_PER_CHUNK`` tracks]: :func:`hierloc.build.triangulation.filter_and_triangulate`
   on the chunk's tracks (it treats every track on its own, so chunks give the very points one
   call would);
6. assembly (the driver): points renumbered in track order, medoid / FREAK / scaled descriptors
   gathered per keyframe from the features files, the map, the global descriptors' PCA.

Determinism: every task's inputs are fixed before it runs (its arguments and the files of earlier
stages), chunks have a fixed size, every task is seeded from its name, and results are assembled in
task order: the map is the same, array for array (every sha256 in the manifest), on any executor
and any number of workers.

The work directory (``work_dir``, ``--work DIR``; a temporary one otherwise) holds each finished
task's result, named by the sha256 of the task's inputs (the image's bytes, not its path or time: the
camera, the settings; the exact poses and matrices of a pair; the match files of the tracks), so
a build started again with the same directory redoes only the tasks whose result is missing, and a
changed setting or image gets new results beside the old. Every file is written atomically
(:mod:`hierloc.atomic`; the many per-task ``.npz`` without an fsync each, so a result that a power
cut left empty is found incomplete and redone), ``.npz`` without pickles (``allow_pickle=False``)
or ``.npy``:

* ``features/KEY.npz``: ``keypoints`` float64 Nx2 (hierloc pixels of the working image),
  ``descriptors`` (uint8 Nx128 SIFT / float32 Nx64 XFeat), ``camera`` (the working camera,
  ``Camera.to_string``), optional ``freak`` uint8 Nx64 + ``freak_valid`` bool N, ``scaled`` float32
  SxNxD, ``global_descriptor`` float32 D and ``thumbnail`` float32 768 (hierloc.localize.thumbnail);
* ``matches/KEY.npz``: ``matches`` int64 Mx2 (keypoint indices in A, B), ``distances`` float32 M,
  ``ratio_matches`` (before the epipolar check), ``verified_matches`` (M), ``inverse_depth_a`` / ``_b``
  float64 (of the verified matches' two-view midpoints, finite ones);
* ``wide/KEY.npy``: int64 Wx2 pairs of a block of keyframes;
* ``tracks/KEY/``: ``obs_track``, ``obs_image``, ``obs_keypoint`` (int64 O), ``obs_xy`` (float64 Ox2,
  undistorted), ``order`` (observations in track order), ``starts`` (T+1), ``geometry.npz``
  (``camera_from_world``, ``K``, ``centres``), and ``done.json`` (written last: the directory is
  complete);
* ``points/KEY.npz``: a chunk's ``split`` (point per observation, chunk-local), ``keep``, ``points``,
  ``valid`` and ``counts`` (JSON).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..atomic import sha256_file, write_json_atomic, write_npy_atomic, write_npz_atomic
from ..config import BuildConfig, FeaturesConfig, RetrievalConfig
from ..geometry import Camera
from ..log import get_logger
from .executors import Executor, Task
from .files import (  # noqa: F401 (re-exported: extend.py and the tests read them here)
    TRACK_ARRAYS,
    WorkFolderError,
    _damaged,
    _load,
    _load_array,
    _load_some,
    result_complete,
    task_key,
    tracks_complete,
    write_result,
)

logger = get_logger("build")

TRACKS_PER_CHUNK = 5000  # tracks per triangulation task; fixed, so the chunks are the same on any executor
KEYFRAMES_PER_BLOCK = 256  # keyframes per wide-pair task
MATCH_COUNTS = ("ratio_matches", "verified_matches")


# --- stage 1: features ---------------------------------------------------------------------------
@dataclass(frozen=True)
class FeatureSpec:
    """What a features task computes (small: pickled per task)."""

    features: FeaturesConfig
    accelerator: RetrievalConfig  # the ONNX Runtime settings (XFeat, the retrieval network), threads 1
    with_freak: bool
    scales: tuple
    retrieval: bool  # also the global descriptor


_WORKER_CACHE: dict = {}  # per process: extractors and networks, made once per worker


def _cached(kind: str, config, make):
    key = (kind, repr(config))
    if key not in _WORKER_CACHE:
        _WORKER_CACHE[key] = make()
    return _WORKER_CACHE[key]


def features_task(out: str, path: str, camera_text: str, spec: FeatureSpec) -> None:
    """Stage 1 for one image: reads ``path``, writes ``out`` (``features/KEY.npz``)."""
    from ..features import make_extractor
    from ..features.freak import compute_freak, create_freak
    from ..images import read_image

    extractor = _cached("extractor", (spec.features, spec.accelerator), lambda: make_extractor(spec.features, spec.accelerator))
    camera = Camera.from_string(camera_text)
    image = read_image(Path(path), extractor.config.max_image_pixels)
    if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
        raise ValueError(f"{path}: image is {image.shape[1]}x{image.shape[0]} but its camera says {camera.width}x{camera.height}")
    # Resized here, by the extractor's rule, so that FREAK sees the very image SIFT saw.
    working = extractor.resize_to_working(image)
    features = extractor(working, camera)
    arrays = {"keypoints": features.keypoints, "descriptors": features.descriptors, "camera": np.array(features.camera.to_string())}
    if spec.with_freak:
        freak = _cached("freak", None, create_freak)
        arrays["freak"], arrays["freak_valid"] = compute_freak(freak, working, features.keypoints, features.scales)
    if spec.scales:
        arrays["scaled"] = extractor.describe_scaled(working, features.keypoints, list(spec.scales))
    if spec.retrieval:
        arrays.update(global_arrays(image, spec))
    write_result(out, **arrays)


def global_arrays(image, spec: FeatureSpec, global_descriptor=None) -> dict:
    """A features file's retrieval arrays for ``image``: its raw global descriptor (``global_descriptor``
    when one was computed already, else the network's, cached per worker) and its thumbnail
    (:mod:`hierloc.localize.thumbnail`)."""
    from ..images import to_grayscale
    from ..localize.retrieval import GlobalDescriptorModel
    from ..localize.thumbnail import thumbnail_descriptor

    if global_descriptor is None:
        model = _cached("retrieval", spec.accelerator, lambda: GlobalDescriptorModel(spec.accelerator))
        global_descriptor = model(image)
    return {
        "global_descriptor": np.array(global_descriptor, dtype=np.float32),
        "thumbnail": thumbnail_descriptor(to_grayscale(image)).astype(np.float32),
    }


# --- stage 2: matching ---------------------------------------------------------------------------
def pair_inverse_depths(xy_a, camera_a: Camera, xy_b, camera_b: Camera, camera_from_world_a, camera_from_world_b, centre_a, centre_b):
    """The inverse depths (along each camera's axis) of the two-view midpoints of matched keypoints
    (per pair: :func:`hierloc.build.pairs.median_depths` gives each keyframe's depth from them); non-finite ones left out."""
    from .pairs import undistort_keypoints

    rays = []
    for xy, camera, camera_from_world in ((xy_a, camera_a, camera_from_world_a), (xy_b, camera_b, camera_from_world_b)):
        xy = undistort_keypoints(xy, camera)
        local = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(camera.K).T
        rays.append(local @ camera_from_world[:3, :3])  # world directions, camera z = 1
    a, b = rays
    baseline = centre_b - centre_a
    aa, bb, ab = (a * a).sum(1), (b * b).sum(1), (a * b).sum(1)
    ad, bd = a @ baseline, b @ baseline
    denominator = aa * bb - ab * ab
    s_inverse = denominator / np.where(np.abs(ad * bb - ab * bd) > 1e-300, ad * bb - ab * bd, np.nan)
    t_inverse = denominator / np.where(np.abs(ab * ad - aa * bd) > 1e-300, ab * ad - aa * bd, np.nan)
    return s_inverse[np.isfinite(s_inverse)], t_inverse[np.isfinite(t_inverse)]


def match_task(out: str, file_a: str, file_b: str, pose: np.ndarray, ratio: float, epipolar_px: float) -> tuple[int, int]:
    """Stage 2 for one pair: ratio + mutual matches kept under the Sampson distance to the known
    epipolar geometry; ``pose``: float64 [camera_from_world_a, camera_from_world_b, K_a|centre_a, K_b|centre_b]
    as 4 4x4 blocks. Writes ``out``; returns (ratio matches, verified matches)."""
    from .pairs import fundamental_from_poses, match_ratio_mutual, sampson_distance, undistort_keypoints

    a, b = (_load_some(f, ("keypoints", "descriptors", "camera")) for f in (file_a, file_b))
    camera_a, camera_b = Camera.from_string(str(a["camera"])), Camera.from_string(str(b["camera"]))
    camera_from_world_a, camera_from_world_b = pose[0], pose[1]
    K_a, K_b, centre_a, centre_b = pose[2, :3, :3], pose[3, :3, :3], pose[2, 3, :3], pose[3, 3, :3]
    m, distance = match_ratio_mutual(a["descriptors"], b["descriptors"], ratio, return_distance=True)
    ratio_matches = len(m)
    if len(m):
        F = fundamental_from_poses(camera_from_world_a, K_a, camera_from_world_b, K_b)
        epipolar = sampson_distance(
            F, undistort_keypoints(a["keypoints"][m[:, 0]], camera_a), undistort_keypoints(b["keypoints"][m[:, 1]], camera_b)
        )
        verified = epipolar <= epipolar_px
        m, distance = m[verified], distance[verified]
    depth_a, depth_b = pair_inverse_depths(
        a["keypoints"][m[:, 0]], camera_a, b["keypoints"][m[:, 1]], camera_b, camera_from_world_a, camera_from_world_b, centre_a, centre_b
    )
    write_result(
        out,
        matches=m.astype(np.int64),
        distances=np.asarray(distance),
        ratio_matches=np.int64(ratio_matches),
        verified_matches=np.int64(len(m)),
        inverse_depth_a=depth_a,
        inverse_depth_b=depth_b,
    )
    return ratio_matches, len(m)


# --- stage 3: wide pairs -------------------------------------------------------------------------
def wide_pairs_task(out: str, geometry_file: str, start: int, end: int, num_wide_pairs: int, angle_deg: float, min_overlap: float) -> None:
    """Stage 3 for keyframes ``start..end``: :func:`hierloc.build.pairs.select_wide_pairs`' choice for each."""
    from .pairs import wide_partners

    g = _load(geometry_file)
    pairs = []
    for i in range(start, end):
        chosen = wide_partners(g["world_from_camera"], g["K"], g["size"], g["depths"], i, num_wide_pairs, angle_deg, min_overlap)
        pairs.extend((min(i, int(j)), max(i, int(j))) for j in chosen)
    write_npy_atomic(out, np.array(pairs, dtype=np.int64).reshape(-1, 2))


# --- stage 4: tracks -----------------------------------------------------------------------------
def tracks_task(out: str, offsets: np.ndarray, match_files: list, feature_files: list, geometry: dict) -> dict:
    """Stage 4: union-find over the verified matches (``match_files``: ``[(i, j, file)]`` in pair
    order), the observations' undistorted keypoints and their track order. Writes ``out/``."""
    from .pairs import undistort_keypoints
    from .triangulation import build_tracks

    started = time.perf_counter()
    matches = []
    for i, j, path in match_files:
        data = _load_some(path, ("matches", "distances"))
        if len(data["matches"]):
            matches.append((int(i), int(j), data["matches"], data["distances"]))
    obs_track, obs_image, obs_keypoint, conflicts = build_tracks(np.asarray(offsets), matches)
    union_s = time.perf_counter() - started
    obs_xy = np.zeros((len(obs_track), 2))
    for k in np.unique(obs_image):
        mine = np.flatnonzero(obs_image == k)
        data = _load_some(feature_files[k], ("keypoints", "camera"))
        obs_xy[mine] = undistort_keypoints(data["keypoints"][obs_keypoint[mine]], Camera.from_string(str(data["camera"])))
    num_tracks = int(obs_track.max()) + 1 if len(obs_track) else 0
    order = np.argsort(obs_track, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(obs_track, minlength=num_tracks))]).astype(np.int64)
    out = Path(out)
    if out.exists():  # a run killed before done.json: its files are rewritten
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for name, array in (
        ("obs_track", obs_track),
        ("obs_image", obs_image),
        ("obs_keypoint", obs_keypoint),
        ("obs_xy", obs_xy),
        ("order", order),
        ("starts", starts),
    ):
        write_npy_atomic(out / f"{name}.npy", array)
    write_npz_atomic(out / "geometry.npz", **geometry)
    summary = {"tracks": num_tracks, "observations": int(len(obs_track)), "conflicts": int(conflicts), "union_s": round(union_s, 3)}
    write_json_atomic(out / "done.json", summary)
    return summary


# --- stage 5: triangulation ----------------------------------------------------------------------
def triangulate_task(out: str, tracks_dir: str, start: int, end: int, config: BuildConfig) -> None:
    """Stage 5 for tracks ``start..end``: their observations (read from ``tracks_dir`` as memory
    maps, shared between workers by the page cache) triangulated and filtered. Writes ``out``."""
    from .triangulation import filter_and_triangulate

    folder = Path(tracks_dir)
    order, starts = (_load_array(folder / f"{n}.npy", mmap=True) for n in ("order", "starts"))
    selected = np.asarray(order[int(starts[start]) : int(starts[end])])
    obs_track = np.asarray(_load_array(folder / "obs_track.npy", mmap=True)[selected]) - start
    obs_image = np.asarray(_load_array(folder / "obs_image.npy", mmap=True)[selected])
    obs_xy = np.asarray(_load_array(folder / "obs_xy.npy", mmap=True)[selected])
    g = _load(folder / "geometry.npz")
    split, points, keep, valid, counts = filter_and_triangulate(
        obs_track, obs_image, obs_xy, g["camera_from_world"], g["K"], g["centres"], config
    )
    write_result(out, split=split, keep=keep, points=points, valid=valid, counts=np.array(json.dumps(counts)))


# --- the driver ----------------------------------------------------------------------------------
class _Stages:
    """Per stage: tasks run, reused from the work directory, seconds."""

    def __init__(self, stats: dict):
        self.stats = stats

    def record(self, stage: str, run: int, reused: int) -> None:
        self.stats[f"tasks_{stage}"] = self.stats.get(f"tasks_{stage}", 0) + run + reused
        self.stats[f"tasks_{stage}_reused"] = self.stats.get(f"tasks_{stage}_reused", 0) + reused


def _run_missing(executor: Executor, stages: _Stages, stage: str, tasks: list[Task], outputs: list[Path]) -> list:
    """Runs the tasks whose output is missing or incomplete; returns their results (None for reused ones)."""
    missing = [index for index, out in enumerate(outputs) if not result_complete(out)]
    damaged = [outputs[i] for i in missing if outputs[i].exists()]
    if damaged:
        logger.warning("%d damaged %s result(s) in the work folder (first: %s); computed again", len(damaged), stage, damaged[0])
    stages.record(stage, len(missing), len(tasks) - len(missing))
    results = [None] * len(tasks)
    for index, value in zip(missing, executor.run(stage, [tasks[i] for i in missing])):
        results[index] = value
    return results


@dataclass
class GraphResult:
    """What the graph gives :func:`hierloc.build.builder.build_map` to assemble the map from."""

    cameras_working: list  # per keyframe, the working camera
    feature_files: list
    observations: dict  # points (shifted world), obs_track, obs_image, obs_keypoint
    origin: np.ndarray
    global_descriptors: np.ndarray | None
    thumbnails: np.ndarray | None = None  # K x 768, with the global descriptors (hierloc.localize.thumbnail)


def run_graph(
    keyframes, features_config, accelerator, config: BuildConfig, with_freak, scales, retrieval, executor, work: Path, stats
) -> GraphResult:
    """Stages 1-5 for ``keyframes`` (:class:`hierloc.map.Keyframe`) on ``executor`` with results in
    ``work``; the caller assembles the map (stage 6)."""
    from .pairs import Geometry, select_pairs

    if work.exists() and not work.is_dir():
        raise ValueError(f"--work {work}: is a file, not a folder; give a new folder (or an earlier build's work folder)")
    work.mkdir(parents=True, exist_ok=True)
    stages = _Stages(stats)
    # 1. features
    spec = FeatureSpec(features_config, replace(accelerator, threads=1), bool(with_freak), tuple(scales), bool(retrieval))
    feature_files, tasks = [], []
    spec_key = asdict(spec)
    for kf in keyframes:
        try:
            # Keyed by the image's content, not its path or time: a recording's keyframes written
            # again by a second run (or read from another node's mount) are the same task.
            identity = [sha256_file(kf.path)]
        except OSError as error:
            raise ValueError(f"{kf.path}: cannot read image of keyframe {kf.name} ({error.strerror or error})") from None
        camera_text = kf.camera.to_string()  # a task's arguments stay small and plain: pickled per task
        out = work / "features" / f"{task_key('features', kf.name, identity, camera_text, spec_key)}.npz"
        feature_files.append(out)
        tasks.append(Task(f"features:{kf.name}", features_task, (str(out), str(kf.path), camera_text, spec)))
    t0 = time.perf_counter()
    _run_missing(executor, stages, "features", tasks, feature_files)
    stats["features_s"] = round(time.perf_counter() - t0, 3)
    cameras, counts = [], []
    for f in feature_files:
        data = _load_some(f, ("camera", "keypoints"))
        cameras.append(Camera.from_string(str(data["camera"])))
        counts.append(len(data["keypoints"]))

    # 2-3. pairs and matching
    t0 = time.perf_counter()
    geometry = Geometry.of(np.stack([kf.world_from_camera for kf in keyframes]), cameras)
    names = [kf.name for kf in keyframes]
    nearest = select_pairs(geometry.world_from_camera, config.num_pairs, config.max_view_angle_deg)
    match_files = _match(executor, stages, work, nearest, names, feature_files, geometry, config)
    stats.update(pairs_nearest=int(len(nearest)))
    wide = np.zeros((0, 2), dtype=np.int64)
    summaries = [_load_some(f, MATCH_COUNTS) for f in match_files]  # the counts only: the matches stay on disk
    if config.num_wide_pairs > 0 and any(int(s["verified_matches"]) for s in summaries):
        depths = _keyframe_depths(nearest, match_files, len(keyframes))
        wide = _wide_pairs(executor, stages, work, geometry, cameras, depths, nearest, config)
        wide_files = _match(executor, stages, work, wide, names, feature_files, geometry, config)
        match_files += wide_files
        summaries += [_load_some(f, MATCH_COUNTS) for f in wide_files]
    stats["ratio_matches"] = int(sum(int(s["ratio_matches"]) for s in summaries))
    stats["verified_matches"] = int(sum(int(s["verified_matches"]) for s in summaries))
    stats["pairs_wide"] = int(len(wide))
    stats["pairs"] = stats["pairs_nearest"] + stats["pairs_wide"]
    stats["matching_s"] = round(time.perf_counter() - t0, 3)

    # 4. tracks
    t0 = time.perf_counter()
    all_pairs = np.concatenate([nearest, wide]).reshape(-1, 2)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    listed = [(int(i), int(j), str(f)) for (i, j), f in zip(all_pairs.tolist(), match_files)]
    tracks_dir = work / "tracks" / task_key("tracks", offsets, [Path(f).name for _, _, f in listed], [p[:2] for p in listed])
    geometry_arrays = {"camera_from_world": geometry.camera_from_world, "K": geometry.K, "centres": geometry.centres}
    summary = tracks_complete(tracks_dir)
    stages.record("tracks", 0 if summary else 1, 1 if summary else 0)
    if summary is None:
        executor.run(
            "tracks", [Task("tracks", tracks_task, (str(tracks_dir), offsets, listed, [str(f) for f in feature_files], geometry_arrays))]
        )
        summary = tracks_complete(tracks_dir)
        if summary is None:
            raise WorkFolderError(f"{tracks_dir}: the tracks just written cannot be read back")
    stats.update(matches_refused_conflict=summary["conflicts"], tracks=summary["tracks"], track_observations=summary["observations"])
    stats["tracks_s"] = round(time.perf_counter() - t0, 3)
    stats["union_find_s"] = summary["union_s"]

    # 5. triangulation in chunks of tracks
    t0 = time.perf_counter()
    observations = _triangulate(executor, stages, work, tracks_dir, summary["tracks"], config, stats)
    stats["triangulation_s"] = round(time.perf_counter() - t0, 3)
    globals_ = thumbnails = None
    if retrieval:
        loaded = [_load_some(f, ("global_descriptor", "thumbnail")) for f in feature_files]
        globals_ = np.stack([data["global_descriptor"] for data in loaded]).astype(np.float32)
        thumbnails = np.stack([data["thumbnail"] for data in loaded]).astype(np.float32)
    return GraphResult(cameras, feature_files, observations, geometry.origin, globals_, thumbnails)


def _match(executor, stages, work: Path, pairs, names, feature_files, geometry, config) -> list[Path]:
    outputs, tasks = [], []
    for i, j in np.asarray(pairs).tolist():
        pose = np.zeros((4, 4, 4))
        pose[0], pose[1] = geometry.camera_from_world[i], geometry.camera_from_world[j]
        pose[2, :3, :3], pose[3, :3, :3] = geometry.K[i], geometry.K[j]
        pose[2, 3, :3], pose[3, 3, :3] = geometry.centres[i], geometry.centres[j]
        out = (
            work
            / "matches"
            / f"{task_key('match', feature_files[i].name, feature_files[j].name, pose, config.ratio, config.epipolar_px)}.npz"
        )
        outputs.append(out)
        tasks.append(
            Task(
                f"match:{names[i]}|{names[j]}",
                match_task,
                (str(out), str(feature_files[i]), str(feature_files[j]), pose, config.ratio, config.epipolar_px),
            )
        )
    _run_missing(executor, stages, "match", tasks, outputs)
    return outputs


def _keyframe_depths(pairs, match_files, num_keyframes) -> np.ndarray:
    """Per keyframe, 1 / the median inverse depth over its pairs' matches (NaN without matches)."""
    inverse = [[] for _ in range(num_keyframes)]
    for (i, j), path in zip(np.asarray(pairs).tolist(), match_files):
        data = _load_some(path, ("matches", "inverse_depth_a", "inverse_depth_b"))
        if len(data["matches"]):
            inverse[i].append(data["inverse_depth_a"])
            inverse[j].append(data["inverse_depth_b"])
    from .pairs import median_depths

    return median_depths(inverse)


def _wide_pairs(executor, stages, work: Path, geometry, cameras, depths, nearest, config) -> np.ndarray:
    known = np.isfinite(depths)
    num = len(cameras)
    if num < 2 or not known.any():
        return np.zeros((0, 2), dtype=np.int64)
    arrays = {
        "world_from_camera": geometry.world_from_camera,
        "depths": np.where(known, depths, np.median(depths[known])),
        "K": np.stack([c.K for c in cameras]),
        "size": np.array([[c.width, c.height] for c in cameras], dtype=np.float64),
    }
    geometry_file = work / "wide" / f"{task_key('wide-geometry', *arrays.values())}.npz"
    if not result_complete(geometry_file):
        write_npz_atomic(geometry_file, **arrays)
    settings = (int(config.num_wide_pairs), float(config.wide_pair_angle_deg), float(config.min_view_overlap))
    outputs, tasks = [], []
    for start in range(0, num, KEYFRAMES_PER_BLOCK):
        end = min(num, start + KEYFRAMES_PER_BLOCK)
        out = work / "wide" / f"{task_key('wide', geometry_file.name, start, end, settings)}.npy"
        outputs.append(out)
        tasks.append(Task(f"wide-pairs:{start}-{end}", wide_pairs_task, (str(out), str(geometry_file), start, end, *settings)))
    _run_missing(executor, stages, "wide_pairs", tasks, outputs)
    existing = {tuple(p) for p in np.asarray(nearest).tolist()}
    chosen = set()
    for out in outputs:
        chosen.update(tuple(p) for p in _load_array(out).tolist())
    return np.array(sorted(chosen - existing), dtype=np.int64).reshape(-1, 2)


def _triangulate(executor, stages, work: Path, tracks_dir: Path, num_tracks: int, config: BuildConfig, stats: dict) -> dict:
    """Stage 5 over fixed chunks of tracks, put back together in the observations' order."""
    folder = tracks_dir
    obs_track, order, starts = (_load_array(folder / f"{n}.npy") for n in ("obs_track", "order", "starts"))
    settings = {k: v for k, v in asdict(config).items() if k in _TRIANGULATION_SETTINGS}
    outputs, tasks = [], []
    for start in range(0, num_tracks, TRACKS_PER_CHUNK):
        end = min(num_tracks, start + TRACKS_PER_CHUNK)
        out = work / "points" / f"{task_key('points', tracks_dir.name, start, end, settings)}.npz"
        outputs.append(out)
        tasks.append(Task(f"triangulate:tracks {start}-{end}", triangulate_task, (str(out), str(folder), start, end, config)))
    _run_missing(executor, stages, "triangulate", tasks, outputs)
    split = np.zeros(len(obs_track), dtype=np.int64)
    keep = np.zeros(len(obs_track), dtype=bool)
    points, valid, counts = [], [], {}
    offset = 0
    for (start, end), out in zip(((s, min(num_tracks, s + TRACKS_PER_CHUNK)) for s in range(0, num_tracks, TRACKS_PER_CHUNK)), outputs):
        chunk = _load(out)
        selected = order[starts[start] : starts[end]]
        split[selected] = chunk["split"] + offset
        keep[selected] = chunk["keep"]
        points.append(chunk["points"])
        valid.append(chunk["valid"])
        offset += len(chunk["points"])
        for key, value in json.loads(str(chunk["counts"])).items():
            counts[key] = counts.get(key, 0) + int(value)
    points = np.concatenate(points) if points else np.zeros((0, 3))
    valid = np.concatenate(valid) if valid else np.zeros(0, dtype=bool)
    stats.update(counts)
    obs_image, obs_keypoint = (_load_array(folder / f"{n}.npy") for n in ("obs_image", "obs_keypoint"))
    renumbered = np.cumsum(valid)[split[keep]] - 1 if keep.any() else np.zeros(0, dtype=np.int64)
    return {"points": points[valid], "obs_track": renumbered, "obs_image": obs_image[keep], "obs_keypoint": obs_keypoint[keep]}


_TRIANGULATION_SETTINGS = (
    "max_points_per_track",
    "triangulation_samples",
    "refine_iterations",
    "max_reprojection_px",
    "min_triangulation_angle_deg",
)


def gather_observations(feature_files: list, obs_image: np.ndarray, obs_keypoint: np.ndarray, names: tuple) -> dict:
    """Per observation, the rows of ``names`` (``descriptors``, ``keypoints``, ``freak``, ...) of its
    keyframe's features file: one file read per keyframe, never every keypoint in memory at once."""
    out: dict = {}
    for k in np.unique(obs_image):
        mine = np.flatnonzero(obs_image == k)
        data = _load_some(feature_files[k], names)
        for name in names:
            if name not in data:
                continue
            rows = data[name][:, obs_keypoint[mine]] if name == "scaled" else data[name][obs_keypoint[mine]]
            if name not in out:
                shape = (rows.shape[0], len(obs_image), *rows.shape[2:]) if name == "scaled" else (len(obs_image), *rows.shape[1:])
                out[name] = np.zeros(shape, dtype=rows.dtype)
            if name == "scaled":
                out[name][:, mine] = rows
            else:
                out[name][mine] = rows
    return out


def feature_dtype(feature_files: list, name: str):
    """dtype and row shape of ``name`` in the features files (for an empty gather)."""
    data = _load_some(feature_files[0], (name,))
    return (data[name].dtype, data[name].shape) if name in data else (None, None)
