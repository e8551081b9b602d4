"""``hierloc map build --images DIR --sfm``: a map from images alone, by structure from motion
(issue 21), on pycolmap (COLMAP's incremental mapper; the ``[sfm]`` extra, x86_64 only: map
building is offline and the robot never imports this module's engine).

The stages (:func:`build_sfm_maps`), each timed in the report:

1. images: every image file under ``DIR`` (or the names of ``--image-list``), at most
   ``--max-images`` of them evenly spaced in name order; an unreadable one is skipped and listed;
2. features: the profile's own extractor (RootSIFT by default, XFeat with ``--profile xfeat``:
   the map must be matched by the features the robot computes) at the profile's working
   resolution, keypoints scaled back to the image's pixels; written into a COLMAP database
   (``WORK/database.db``) through pycolmap's API (cameras and images by ``pycolmap.import_images``,
   then keypoints and, for SIFT, descriptors) and kept in ``WORK/features/`` for ``--resume``;
3. pairs: every pair up to ``--exhaustive-max`` images; above, each image's ``--retrieval-pairs``
   nearest by the retrieval student's global descriptors (hloc's ``pairs_from_retrieval``), plus
   ``--sequential K`` neighbours in name order;
4. matching: hierloc's matcher (mutual nearest neighbours with the ratio test,
   :func:`hierloc.pairs.match_ratio_mutual`, ``build.ratio``), written into the database;
5. verification and mapping by pycolmap (``verify_matches``, ``incremental_mapping``); known
   intrinsics (``--camera``, ``--calibration``) are held fixed, unknown ones refined (one shared
   camera, or one per image with ``--camera-per-image``);
6. optionally ``--align FILE``: a robust similarity from the model's camera centres to known
   positions (:func:`align_similarity`), applied to the reconstruction; recorded in the manifest;
7. the hierloc map: the reconstruction written as a COLMAP model and converted by
   :func:`hierloc.import_colmap.import_colmap` (one path for every COLMAP model), with the
   in-memory features.

The largest model becomes the map; the others are listed by image name (``--all-models`` writes
each as its own map). Without ``--align`` the map's units are ``arbitrary``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .inputs import inside_folder, numbered_lines
from .log import Progress, get_logger

logger = get_logger("sfm")

SFM_EXTRA = "structure from motion needs pycolmap, the [sfm] extra: pip install 'hierloc[sfm]' (x86_64 only)"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm")
MIN_IMAGES = 3
# COLMAP's default RANSAC cap is 10,000 trials per model (E, F, H). Pairs that do not overlap keep
# ~1 % of hierloc's 2,000 keypoints as chance mutual-ratio matches (templering: 147 of 253 pairs,
# median 23 matches), above COLMAP's 15-match floor, and each ran to the cap: verification took
# 18.8-23 s; at 2,000 trials 7.1 s with 18,563 instead of 18,609 inlier matches (load 2.5).
VERIFY_MAX_TRIALS = 2000


class SfmError(ValueError):
    """Structure from motion cannot run or gave no usable model (the message says why)."""


def import_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise SfmError(SFM_EXTRA) from None
    return pycolmap


@dataclass
class SfmOptions:
    """What ``hierloc map build --sfm`` takes besides the images, the profile and ``--out``."""

    camera: object = None  # a hierloc Camera: known intrinsics of every image (held fixed); None: unknown, refined
    camera_per_image: bool = False  # unknown intrinsics, one camera per image (mixed cameras)
    sequential: int = 0  # pairs with the K next images in name order
    retrieval_pairs: int = 20  # above exhaustive_max: each image's nearest by global descriptor
    # every pair up to this many images: N (N - 1) / 2 pairs, fewer than retrieval's <= K N while N <= 2 K + 1 (41)
    exhaustive_max: int = 41
    # A pair with fewer matches is not verified. Pairs that do not overlap keep ~1 % of 2,000
    # keypoints as chance mutual-ratio matches (templering: median 23, 90 % below 29) and RANSAC
    # runs to its cap on each; the pairs of 24-36 matches that verified held 15-19 inliers (at
    # COLMAP's floor of 15), and COLMAP's own matcher gave 18 of its 253 pairs >= 15 matches unverified.
    min_pair_matches: int = 30
    max_images: int | None = None
    image_list: str | None = None
    resume: bool = False
    align: str | None = None
    align_max_error: float | None = None  # inlier threshold of the alignment, target units; None: 5 % of the spread
    all_models: bool = False
    work_dir: str | None = None
    units: str | None = None  # of the aligned map (default metres); unaligned maps are "arbitrary"
    retrieval: bool = True  # keyframe global descriptors in the map
    seed: int = 0
    progress: bool = True


@dataclass
class _ImageFeatures:
    name: str
    width: int
    height: int
    keypoints: np.ndarray  # float64 Nx2, pixels of the image (COLMAP's convention = hierloc's)
    descriptors: np.ndarray  # the profile's kind
    sigmas: np.ndarray  # float64 N, COLMAP's keypoint scale (half OpenCV's size) in image pixels


@dataclass
class SfmModel:
    """One map made by :func:`build_sfm_maps` with its report."""

    map: object
    stats: dict
    report: dict = field(default_factory=dict)


# --- stage 1: images -------------------------------------------------------------------------------
def list_images(images_dir, image_list=None, max_images: int | None = None) -> list[str]:
    """The image names (relative, '/'-separated) to reconstruct, in name order."""
    root = Path(images_dir)
    if not root.is_dir():
        raise SfmError(f"--images {root}: not a directory")
    if image_list:
        path = Path(image_list)
        if not path.is_file():
            raise SfmError(f"--image-list {path}: file not found")
        names = []
        for number, line in numbered_lines(path, "image list", SfmError):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split()
            # a name per line, or a TUM rgb.txt-style "stamp name" line (the --image-list of --trajectory)
            name = fields[1] if len(fields) == 2 and _is_number(fields[0]) else line
            try:
                inside_folder(root, name, f"--images {root}")
            except ValueError as error:
                raise SfmError(f"--image-list {path}:{number}: {error}") from None
            names.append(name)
        missing = [n for n in names if not (root / n).is_file()]
        if missing:
            raise SfmError(f"--image-list {path}: {len(missing)} names are not files under {root} (first: {missing[0]!r})")
        names = sorted(dict.fromkeys(names))
    else:
        names = sorted(
            p.relative_to(root).as_posix()
            for p in root.rglob("*")
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not any(part.startswith(".") for part in p.relative_to(root).parts)
        )
    if max_images is not None:
        if max_images < MIN_IMAGES:
            raise SfmError(f"--max-images {max_images}: structure from motion needs at least {MIN_IMAGES} images")
        if len(names) > max_images:
            keep = np.unique(np.round(np.linspace(0, len(names) - 1, max_images)).astype(int))
            logger.info("--max-images %d: %d of %d images, evenly spaced in name order", max_images, len(keep), len(names))
            names = [names[i] for i in keep]
    if len(names) < MIN_IMAGES:
        raise SfmError(f"--images {root}: {len(names)} image(s); structure from motion needs at least {MIN_IMAGES}")
    return names


# --- stage 2: features ---------------------------------------------------------------------------
def _extractor(profile):
    from .features import make_extractor

    features = profile.features
    if profile.build.resize_max is not None:  # map features at build.resize_max, as hierloc.build
        features = replace(features, resize_max=int(profile.build.resize_max))
    return make_extractor(features, profile.retrieval), features


def extract_features(root: Path, name: str, extractor, max_pixels: int) -> _ImageFeatures:
    """The profile's local features of one image, keypoints in the image's own pixels."""
    from .images import read_image

    image = read_image(root / name, max_pixels)
    height, width = image.shape
    working = extractor.resize_to_working(image)
    features = extractor(working, None)
    scale_x, scale_y = working.shape[1] / width, working.shape[0] / height
    # hierloc's pixels have the image's edges at 0 and W: a resize scales them by the size ratio
    keypoints = features.keypoints / np.array([scale_x, scale_y])
    sigmas = 0.5 * np.asarray(features.scales, np.float64) / scale_x
    return _ImageFeatures(name, width, height, keypoints, np.ascontiguousarray(features.descriptors), sigmas)


def _features_path(work: Path, index: int) -> Path:
    return work / "features" / f"{index:06d}.npz"


def _image_digest(path: Path) -> str:
    """The sha256 of an image file: a work folder's features are keyed by what they came from."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _save_features(work: Path, index: int, f: _ImageFeatures, digest: str) -> None:
    from .atomic import write_npz_atomic

    write_npz_atomic(
        _features_path(work, index),
        name=np.array(f.name),
        image_sha256=np.array(digest),
        size=np.array([f.width, f.height]),
        keypoints=f.keypoints,
        descriptors=f.descriptors,
        sigmas=f.sigmas,
    )


def _load_features(work: Path, index: int, name: str, digest: str) -> _ImageFeatures | None:
    """An earlier run's features of ``name``, when they were computed from this very file
    (``digest``) and read back whole; a damaged or stale file is logged by name and redone."""
    path = _features_path(work, index)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["name"]) != name or "image_sha256" not in data or str(data["image_sha256"]) != digest:
                logger.info("%s: computed from another image (or an older hierloc); redone", path)
                return None
            width, height = (int(v) for v in data["size"])
            keypoints, descriptors, sigmas = data["keypoints"], data["descriptors"], data["sigmas"]
    except Exception as error:  # truncated, not a zip, a missing array, a damaged .npy header
        logger.warning("%s: damaged (%s); its features are computed again", path, type(error).__name__)
        return None
    if not (keypoints.ndim == 2 and keypoints.shape[1] == 2 and len(descriptors) == len(keypoints) == len(sigmas)):
        logger.warning("%s: arrays of inconsistent shapes; its features are computed again", path)
        return None
    if not (np.isfinite(keypoints).all() and np.isfinite(sigmas).all()):
        logger.warning("%s: non-finite keypoints; its features are computed again", path)
        return None
    return _ImageFeatures(name, width, height, keypoints, descriptors, sigmas)


# --- stage 3: pairs ------------------------------------------------------------------------------
def select_pairs(num: int, options: SfmOptions, global_descriptors: np.ndarray | None = None) -> np.ndarray:
    """Image pairs (i < j): all up to ``exhaustive_max`` images; above, each image's
    ``retrieval_pairs`` nearest by global descriptor (cosine), and ``sequential`` neighbours."""
    pairs: set[tuple[int, int]] = set()
    if num <= options.exhaustive_max or global_descriptors is None:
        pairs.update((i, j) for i in range(num) for j in range(i + 1, num))
    else:
        unit = global_descriptors / np.maximum(np.linalg.norm(global_descriptors, axis=1, keepdims=True), 1e-12)
        similarity = unit @ unit.T
        np.fill_diagonal(similarity, -np.inf)
        k = min(options.retrieval_pairs, num - 1)
        nearest = np.argsort(-similarity, axis=1, kind="stable")[:, :k]
        pairs.update((min(i, int(j)), max(i, int(j))) for i in range(num) for j in nearest[i])
    for i in range(num):
        pairs.update((i, j) for j in range(i + 1, min(num, i + 1 + options.sequential)))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def global_descriptors(root: Path, names: list[str], profile) -> np.ndarray | None:
    """The retrieval student's raw descriptor of every image; None without the model (then every
    pair is matched, with a warning)."""
    from .images import read_image
    from .retrieval import GlobalDescriptorModel

    try:
        model = GlobalDescriptorModel(profile.retrieval)
    except FileNotFoundError as error:
        logger.warning("no retrieval model (%s): every pair of the %d images is matched", error, len(names))
        return None
    out = np.empty((len(names), model.dim), np.float32)
    for i, name in enumerate(names):
        out[i] = model(read_image(root / name, profile.features.max_image_pixels))
    return out


# --- stage 6: alignment --------------------------------------------------------------------------
def read_positions(path, names: list[str]) -> dict[str, np.ndarray]:
    """Known camera centres by image name, from ``--align``: a COLMAP model folder, a TUM
    trajectory (``.tum``, or 8 numeric columns; matched to images whose name is a timestamp), or
    a text/CSV file of ``name x y z`` (commas or spaces; ``#`` comments; a header line is skipped)."""
    path = Path(path)
    if path.is_dir():
        from .formats.colmap import read_model

        model = read_model(path)
        return {image.name: image.world_from_camera[:3, 3] for image in model.images.values()}
    if not path.is_file():
        raise SfmError(f"--align {path}: no such file or COLMAP model folder")
    from .inputs import text_lines

    lines = list(text_lines(path, "--align position file", SfmError))
    if not lines:
        raise SfmError(f"--align {path}: no positions in the file")
    first = lines[0][1].replace(",", " ").split()
    if path.suffix.lower() == ".tum" or (len(first) == 8 and all(_is_number(v) for v in first)):
        return _tum_positions(path, names)
    positions = {}
    for index, (number, line) in enumerate(lines):
        fields = line.replace(",", " ").split()
        if len(fields) != 4 or not all(_is_number(v) for v in fields[1:]):
            if index == 0:
                continue  # a header ("name,x,y,z")
            raise SfmError(f"--align {path}:{number}: expected 'name x y z', got {line[:80]!r}")
        xyz = np.array([float(v) for v in fields[1:]])
        if not np.isfinite(xyz).all():
            raise SfmError(f"--align {path}:{number}: position is not finite")
        positions[fields[0]] = xyz
    return positions


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _tum_positions(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    """A TUM trajectory's centres matched to images named by their timestamp (TUM's own
    ``1305031102.175304.png``), each to the nearest pose within half the trajectory's median step."""
    from .formats.tum import read_tum

    try:
        poses = read_tum(path)
    except ValueError as error:
        raise SfmError(f"--align {error}") from None
    stamps = np.array([t for t, _ in poses])
    order = np.argsort(stamps)
    stamps = stamps[order]
    centres = np.array([poses[i][1][:3, 3] for i in order])
    tolerance = 0.5 * float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1e-3
    positions = {}
    for name in names:
        stem = Path(name).stem
        if not _is_number(stem):
            continue
        t = float(stem)
        i = int(np.clip(np.searchsorted(stamps, t), 1, max(len(stamps) - 1, 1)))
        best = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - t))
        if abs(stamps[best] - t) <= tolerance:
            positions[name] = centres[best]
    if not positions:
        raise SfmError(f"--align {path}: no image name is a timestamp of the trajectory (TUM: images named by their timestamp)")
    return positions


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity ``target ~ s R source + t`` (Umeyama 1991): (s, R, t)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mu_s, target - mu_t
    covariance = b.T @ a / len(source)
    U, D, Vt = np.linalg.svd(covariance)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    variance = (a * a).sum() / len(source)
    scale = float(np.trace(np.diag(D) @ S) / variance) if variance > 0 else 1.0
    return scale, R, mu_t - scale * R @ mu_s


def align_similarity(source: np.ndarray, target: np.ndarray, max_error: float | None = None, seed: int = 0, trials: int = 2000) -> dict:
    """A similarity from ``source`` (SfM centres) to ``target`` (known ones) robust to outliers:
    RANSAC on 3-point samples (Umeyama), inliers within ``max_error`` (target units; default 5 %
    of the target's median distance to its median), then Umeyama on the inliers, iterated while
    the inlier set grows. Returns scale, rotation, translation, the 4x4 ``target_from_sfm`` (s R | t),
    per-point residuals and the inlier mask."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    num = len(source)
    if num < 3:
        raise SfmError(f"--align: {num} image(s) with a known position; a similarity needs at least 3")
    spread = float(np.median(np.linalg.norm(target - np.median(target, axis=0), axis=1)))
    threshold = float(max_error) if max_error is not None else 0.05 * spread
    if not threshold > 0:
        raise SfmError("--align: the known positions are all the same point (no scale to align to)")

    def residuals(s, R, t):
        return np.linalg.norm(source @ R.T * s + t - target, axis=1)

    rng = np.random.default_rng(seed)
    best = np.ones(num, bool)
    best_count = -1
    needed = trials if num > 3 else 1
    trial = 0
    while trial < min(needed, trials):
        trial += 1
        sample = rng.choice(num, 3, replace=False)
        if np.linalg.matrix_rank(source[sample] - source[sample].mean(axis=0), tol=1e-9) < 2:
            continue  # collinear: no rotation
        inliers = residuals(*umeyama(source[sample], target[sample])) <= threshold
        if inliers.sum() > best_count:
            best, best_count = inliers, int(inliers.sum())
            # RANSAC's adaptive stop: enough samples to draw an all-inlier one with 99.9 % confidence
            all_inliers = (best_count / num) ** 3
            needed = 1 if all_inliers >= 1 else int(np.ceil(np.log(1e-3) / np.log1p(-min(all_inliers, 1 - 1e-12))))
    if best.sum() < 3:
        best = np.ones(num, bool)  # nothing agrees within the threshold: all, and the residuals say so
    for _ in range(10):
        s, R, t = umeyama(source[best], target[best])
        refreshed = residuals(s, R, t) <= threshold
        if refreshed.sum() < 3 or (refreshed == best).all():
            break
        best = refreshed
    s, R, t = umeyama(source[best], target[best])
    error = residuals(s, R, t)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * R, t
    return {"scale": s, "rotation": R, "translation": t, "target_from_sfm": T, "residuals": error, "inliers": best, "threshold": threshold}


# --- the pipeline --------------------------------------------------------------------------------
class _Timer:
    def __init__(self, stages: dict):
        self.stages = stages

    def __call__(self, key: str):
        self.key = key
        return self

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *_):
        self.stages[self.key] = round(self.stages.get(self.key, 0.0) + time.perf_counter() - self.t0, 3)


def _state(work: Path) -> dict:
    path = work / "state.json"
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def _set_state(work: Path, **values) -> None:
    from .atomic import write_json_atomic

    write_json_atomic(work / "state.json", {**_state(work), **values})


def default_work_dir(out) -> Path:
    out = Path(out)
    return out.parent / f"{out.name}.sfm"


def build_sfm_maps(images_dir, profile=None, options: SfmOptions | None = None, out=None) -> list[SfmModel]:
    """Structure from motion on the images of ``images_dir`` -> hierloc maps, the largest model
    first (only it, unless ``options.all_models``). ``out`` names the default work folder
    (``OUT.sfm``: the COLMAP database, the features and the models, kept for ``--resume``)."""
    from .config import load_profile

    started = time.perf_counter()
    options = options or SfmOptions()
    profile = profile or load_profile("default")
    pycolmap = import_pycolmap()
    # COLMAP logs every step through glog on stderr: errors only, unless hierloc logs debug
    pycolmap.logging.minloglevel = 0 if logger.isEnabledFor(logging.DEBUG) else 2
    root = Path(images_dir)
    work, names, fresh = _open_work(root, options, profile, out)
    database = work / "database.db"
    stages: dict = {}
    timer = _Timer(stages)
    # features (and the readable images)
    extractor, features_config = _extractor(profile)
    features, unreadable = _extract_all(root, names, work, fresh, extractor, features_config, options, timer)
    if len(features) < MIN_IMAGES:
        raise SfmError(
            f"--images {root}: {len(features)} readable image(s) of {len(names)}; structure from motion needs at least {MIN_IMAGES}"
            + (f" (unreadable: {', '.join(u['name'] for u in unreadable[:5])})" if unreadable else "")
        )
    sizes = {(f.width, f.height) for f in features}
    if options.camera is None and not options.camera_per_image and len(sizes) > 1:
        raise SfmError(
            f"--images {root}: the images have {len(sizes)} sizes ({sorted(sizes)[:3]}): one camera cannot fit all: --camera-per-image"
        )
    camera = _camera_for_images(options.camera, sizes) if options.camera is not None else None

    with timer("database_s"):
        image_ids = _write_database(pycolmap, database, root, features, camera, options, fresh)

    pairs, matching = _match_and_verify(pycolmap, database, root, work, features, image_ids, profile, options, fresh, timer)
    with timer("mapping_s"):
        reconstructions = _map(pycolmap, database, root, work, camera is not None, options, fresh, len(features))
    reconstructions = sorted(reconstructions, key=lambda r: -r.num_reg_images())
    if not reconstructions or reconstructions[0].num_reg_images() == 0:
        raise SfmError(
            f"--images {root}: nothing registered: the mapper found no model in {len(features)} images "
            f"({len(pairs)} pairs matched, {matching['verified_pairs']} verified): do the images overlap?"
        )

    readable = [f.name for f in features]
    by_name = {f.name: f for f in features}
    models_images = [sorted(r.images[i].name for i in r.reg_image_ids()) for r in reconstructions]
    if len(reconstructions) > 1:
        logger.warning(
            "the mapper made %d models (%s images); %s",
            len(reconstructions),
            " + ".join(str(len(m)) for m in models_images),
            "each is written (--all-models)" if options.all_models else "the largest is kept (--all-models writes each)",
        )
    base_report = {
        "images": len(names),
        "readable": len(features),
        "unreadable": unreadable,
        "pairs": int(len(pairs)),
        "pairs_verified": matching["verified_pairs"],
        "matches": matching["matches"],
        "pairs_below_min_matches": matching["weak_pairs"],
        "inlier_matches": matching["inlier_matches"],
        "camera": "known (fixed)" if camera is not None else ("unknown, one per image" if options.camera_per_image else "unknown, shared"),
        "features": {"kind": getattr(extractor, "descriptor_kind", features_config.kind), "resize_max": int(features_config.resize_max)},
        "work_dir": str(work),
        "pycolmap": pycolmap.__version__,
    }
    context = (work, database, root, profile, extractor, features_config, options, pycolmap)
    results = _write_models(reconstructions, models_images, readable, by_name, base_report, stages, started, context)
    results = [SfmModel(built, stats, report) for built, stats, report in results]
    return results


def _open_work(root: Path, options, profile, out) -> tuple[Path, list[str], bool]:
    """The work folder (``OUT.sfm`` or ``--work``), the image names, and whether it starts afresh
    (else ``--resume`` continues a folder made from the same images, profile and camera)."""
    if options.work_dir is None and out is None:
        raise SfmError("build_sfm_maps: give options.work_dir or out")
    work = Path(options.work_dir) if options.work_dir else default_work_dir(out)
    if options.camera is not None and options.camera_per_image:
        raise SfmError("--camera-per-image is for unknown intrinsics; --camera/--calibration give one known camera")
    names = list_images(root, options.image_list, options.max_images)
    signature = {"images": names, "profile": profile.name, "camera": options.camera.to_string() if options.camera else None}
    signature["camera_per_image"] = bool(options.camera_per_image)
    if options.resume:
        previous = _state(work).get("signature")
        if previous is None:
            logger.warning("--resume: nothing to resume in %s; starting afresh", work)
        elif previous != signature:
            raise SfmError(f"--resume: {work} was made from other images, profile or camera; run without --resume (it starts afresh)")
    if options.align:  # a missing or bad --align file is refused now, not after the mapping
        read_positions(options.align, names)
    fresh = not (options.resume and _state(work).get("signature") == signature)
    if fresh:
        clear_work_dir(work)
    if fresh:
        _set_state(work, signature=signature)
    return work, names, fresh


#: the file that makes a folder hierloc's SfM work folder: it lists what hierloc writes there, and
#: only what it lists is ever deleted (a user's COLMAP folder given as --work is never emptied)
WORK_MARKER = "hierloc-sfm-work.json"
WORK_ENTRIES = ("database.db", "features", "sparse", "models", "state.json", "pairs.txt", "images")


def claim_work_dir(work: Path) -> None:
    """Make ``work`` hierloc's SfM work folder, or refuse it: a file, or a folder that holds
    anything without :data:`WORK_MARKER` (not ours: nothing in it may be reused or deleted)."""
    from .atomic import write_json_atomic

    if work.exists() and not work.is_dir():
        raise SfmError(f"--work {work}: is a file, not a folder; give a new or empty folder (or an earlier build's work folder)")
    marker = work / WORK_MARKER
    if work.is_dir() and not marker.is_file():
        present = sorted(os.listdir(work))
        if present:
            shown = ", ".join(present[:5]) + (f" and {len(present) - 5} more" if len(present) > 5 else "")
            raise SfmError(
                f"--work {work}: holds {shown} and no {WORK_MARKER}: not a hierloc work folder; refusing to reuse or delete "
                "anything in it: give a new or empty folder"
            )
    if not marker.is_file():
        work.mkdir(parents=True, exist_ok=True)
        write_json_atomic(marker, {"written_by": "hierloc map build --sfm", "entries": list(WORK_ENTRIES)})


def clear_work_dir(work: Path) -> None:
    """Delete what an earlier build wrote in ``work`` (:func:`claim_work_dir` first): only the
    entries the folder's marker lists, which are the ones hierloc writes."""
    claim_work_dir(work)
    try:
        listed = json.loads((work / WORK_MARKER).read_text()).get("entries", [])
    except (OSError, ValueError, AttributeError):
        raise SfmError(f"{work / WORK_MARKER}: damaged (not the JSON hierloc writes); remove it only if the folder is hierloc's") from None
    for entry in [e for e in listed if e in WORK_ENTRIES and e != "images"]:  # images: a bag's, written before this
        target = work / entry
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()


def _extract_all(root, names, work, fresh, extractor, features_config, options, timer) -> tuple[list, list[dict]]:
    """Every image's features (kept in the work folder for ``--resume``); unreadable images skipped and listed."""
    features: list[_ImageFeatures] = []
    unreadable: list[dict] = []
    bar = Progress(len(names), "features", options.progress, logger=logger)
    with timer("features_s"):
        for index, name in enumerate(names):
            try:
                digest = _image_digest(root / name)
            except OSError as error:
                logger.warning("skipped: %s: cannot read (%s)", root / name, error.strerror or error)
                unreadable.append({"name": name, "reason": f"cannot read ({error.strerror or error})"})
                bar.update()
                continue
            found = _load_features(work, index, name, digest) if not fresh else None
            if found is None:
                try:
                    found = extract_features(root, name, extractor, features_config.max_image_pixels)
                except ValueError as error:  # unreadable, empty, corrupt, oversized: skipped and listed
                    logger.warning("skipped: %s", error)
                    unreadable.append({"name": name, "reason": str(error)})
                    bar.update()
                    continue
                _save_features(work, index, found, digest)
            features.append(found)
            bar.update()
    return features, unreadable


def _match_and_verify(pycolmap, database, root, work, features, image_ids, profile, options, fresh, timer) -> tuple[list, dict]:
    """Pairs (exhaustive, retrieval, sequential), hierloc's matches into the database, and
    pycolmap's geometric verification: the pairs and the counts of each step."""
    with timer("pairs_s"):
        descriptors = None
        if len(features) > options.exhaustive_max:
            descriptors = global_descriptors(root, [f.name for f in features], profile)
        pairs = select_pairs(len(features), options, descriptors)
    from .pairs import match_ratio_mutual

    db = pycolmap.Database.open(str(database))
    bar = Progress(len(pairs), "matching", options.progress, logger=logger)
    num_matches = weak_pairs = 0
    with timer("matching_s"):
        try:
            for i, j in pairs:
                id_i, id_j = image_ids[features[i].name], image_ids[features[j].name]
                if not fresh and db.exists_matches(id_i, id_j):
                    bar.update()
                    continue
                m = match_ratio_mutual(features[i].descriptors, features[j].descriptors, profile.build.ratio)
                if len(m) < options.min_pair_matches:  # chance matches: stored empty, so that RANSAC never runs on them
                    m = m[:0]
                    weak_pairs += 1
                db.write_matches(id_i, id_j, m.astype(np.uint32))
                num_matches += len(m)
                bar.update()
        finally:
            db.close()
    pairs_file = work / "pairs.txt"
    pairs_file.write_text("".join(f"{features[i].name} {features[j].name}\n" for i, j in pairs))

    with timer("verification_s"):
        if fresh or not _state(work).get("verified"):
            db = pycolmap.Database.open(str(database))
            db.clear_two_view_geometries()
            db.close()
            verify = pycolmap.TwoViewGeometryOptions()
            verify.ransac.max_num_trials = VERIFY_MAX_TRIALS
            verify.ransac.random_seed = options.seed
            pycolmap.verify_matches(str(database), str(pairs_file), verify)
            _set_state(work, verified=True)
        db = pycolmap.Database.open(str(database))
        _, inlier_counts = db.read_two_view_geometry_num_inliers()
        verified_pairs = int(sum(1 for n in inlier_counts if n > 0))  # pairs with a geometry (COLMAP stores failures too)
        inlier_matches = int(sum(inlier_counts))
        db.close()
    counts = {"matches": num_matches, "weak_pairs": weak_pairs, "verified_pairs": verified_pairs, "inlier_matches": inlier_matches}
    return pairs, counts


def _write_models(reconstructions, models_images, readable, by_name, base_report, stages, started, context) -> list[tuple]:
    """Each model kept (the largest, or all with ``--all-models``) aligned, written as a COLMAP
    model and imported as a hierloc map: ``[(map, stats, report)]``."""
    work, database, root, profile, extractor, features_config, options, pycolmap = context
    results = []
    chosen = range(len(reconstructions)) if options.all_models else range(1)
    for index in chosen:
        reconstruction = reconstructions[index]
        t0 = time.perf_counter()
        report = dict(base_report)
        report.update(_model_report(reconstruction, readable, models_images, index))
        report["stage_s"] = dict(stages)
        alignment = None
        if options.align:
            try:
                alignment = _align(pycolmap, reconstruction, options)
                report["alignment"] = alignment
            except SfmError as error:
                if index == 0:
                    raise
                # --all-models: a small model without 3 known positions is written unaligned
                logger.warning("model %d not aligned (units arbitrary): %s", index + 1, error)
        units = (options.units or "metres") if alignment else "arbitrary"
        model_dir = work / "models" / str(index)
        if model_dir.exists():
            shutil.rmtree(model_dir)
        model_dir.mkdir(parents=True)
        reconstruction.write_text(str(model_dir))
        built, stats = _import(model_dir, database, root, profile, extractor, features_config, by_name, reconstruction, units, options)
        report["stage_s"]["alignment_and_import_s"] = round(time.perf_counter() - t0, 3)
        report["build_time_s"] = round(time.perf_counter() - started, 3)
        built.metadata["sfm"] = _jsonable(report)
        stats.update(
            registered=report["registered"],
            total_images=report["images"],
            sfm_points=report["sfm_points"],
            sfm_mean_reprojection_error_px=report["sfm_mean_reprojection_error_px"],
        )
        results.append((built, stats, report))
    return results


def _camera_for_images(camera, sizes):
    """The known camera at the images' size (scaled when only the resolution differs)."""
    from .features import camera_for

    (width, height), *others = sorted(sizes)
    if others:
        raise SfmError(f"--camera: one camera for images of {len(sizes)} sizes ({sorted(sizes)[:3]}): give images of one size")
    try:
        return camera_for(camera, width, height)
    except ValueError as error:
        raise SfmError(f"--camera {camera.to_string()}: {error}") from None


def _write_database(pycolmap, database: Path, root: Path, features: list, camera, options: SfmOptions, fresh: bool) -> dict:
    """Cameras and images by ``pycolmap.import_images``, then each image's keypoints (x, y, scale,
    orientation 0) and, for SIFT, its descriptors: name -> image id."""
    if fresh or not database.is_file():
        if database.exists():
            database.unlink()
        pycolmap.Database.open(str(database)).close()
        reader = pycolmap.ImageReaderOptions()
        if camera is not None:
            reader.camera_model = camera.model
            reader.camera_params = ",".join(repr(float(p)) for p in camera.params)
        mode = pycolmap.CameraMode.PER_IMAGE if options.camera_per_image else pycolmap.CameraMode.SINGLE
        pycolmap.import_images(str(database), str(root), mode, image_names=[f.name for f in features], options=reader)
    db = pycolmap.Database.open(str(database))
    try:
        image_ids = {image.name: int(image.image_id) for image in db.read_all_images()}
        missing = [f.name for f in features if f.name not in image_ids]
        if missing:
            raise SfmError(f"{database}: lacks {len(missing)} of the images (first: {missing[0]}); run without --resume")
        for f in features:
            image_id = image_ids[f.name]
            if db.exists_keypoints(image_id) and not fresh:
                continue
            keypoints = np.column_stack([f.keypoints, f.sigmas, np.zeros(len(f.keypoints))]).astype(np.float32)
            db.write_keypoints(image_id, keypoints)
            if f.descriptors.dtype == np.uint8 and f.descriptors.shape[1] == 128:  # SIFT; XFeat's floats stay in WORK/features
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, f.descriptors))
    finally:
        db.close()
    return image_ids


def _map(pycolmap, database: Path, root: Path, work: Path, known_camera: bool, options: SfmOptions, fresh: bool, num_images: int) -> list:
    sparse = work / "sparse"
    if not fresh and _state(work).get("mapped") and sparse.is_dir():
        found = [pycolmap.Reconstruction(str(d)) for d in sorted(sparse.iterdir()) if d.is_dir()]
        if found:
            logger.info("--resume: %d model(s) from %s", len(found), sparse)
            return found
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir(parents=True)
    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.min_model_size = MIN_IMAGES
    mapper.random_seed = options.seed
    # Pairs of 15-30 inliers (COLMAP's default floor is 15) slowed the mapper 2.4x: on templering's
    # 23 images it took 60-65 s on hierloc's matches against 31.5 s on pycolmap's own (load 11-12),
    # and 25 s with this floor, all 23 registered either way (3,144 points instead of 3,216).
    mapper.min_num_matches = max(15, options.min_pair_matches)
    # COLMAP's registration thresholds (30 PnP inliers, 100 for the first pair) suit its ~8,000
    # SIFT features an image; hierloc's maps have 2,000 keypoints. sacre_coeur (10 Flickr photos,
    # unknown intrinsics) registered 3 + 3 images in two models with them, 10 with 15 and 50 (and
    # 10 with COLMAP's defaults and the pair floor of 15, but templering then mapped 3x slower).
    mapper.mapper.abs_pose_min_num_inliers = 15
    mapper.mapper.init_min_num_inliers = 50
    if known_camera:  # known intrinsics stay as given
        mapper.ba_refine_focal_length = False
        mapper.ba_refine_principal_point = False
        mapper.ba_refine_extra_params = False
        mapper.mapper.abs_pose_refine_focal_length = False
        mapper.mapper.abs_pose_refine_extra_params = False
    registered = [0]

    def next_image():
        registered[0] += 1
        if options.progress and (registered[0] % max(1, num_images // 10) == 0):
            logger.info("mapping: %d images registered", registered[0])

    found = pycolmap.incremental_mapping(str(database), str(root), str(sparse), mapper, next_image_callback=next_image)
    _set_state(work, mapped=True)
    return list(found.values())


def _model_report(reconstruction, readable: list[str], models_images: list, index: int) -> dict:
    mine = set(models_images[index])
    tracks = [p.track.length() for p in reconstruction.points3D.values()]
    return {
        "model": index,
        "models": len(models_images),
        "registered": len(mine),
        "unregistered": [n for n in readable if n not in mine],
        "other_models": [{"model": k, "images": names} for k, names in enumerate(models_images) if k != index],
        "sfm_points": int(reconstruction.num_points3D()),
        "sfm_mean_track_length": float(np.mean(tracks)) if tracks else 0.0,
        "sfm_mean_reprojection_error_px": float(reconstruction.compute_mean_reprojection_error()),
        "cameras": [str(c.model.name if hasattr(c.model, "name") else c.model) for c in reconstruction.cameras.values()],
    }


def _align(pycolmap, reconstruction, options: SfmOptions) -> dict:
    """Aligns ``reconstruction`` in place to ``--align``'s positions; the record for the manifest."""
    names = {image_id: reconstruction.images[image_id].name for image_id in reconstruction.reg_image_ids()}
    known = read_positions(options.align, list(names.values()))
    by_base = {Path(k).name: v for k, v in known.items()}
    source, target, matched = [], [], []
    for image_id, name in names.items():
        position = known.get(name)
        if position is None:
            position = by_base.get(Path(name).name)
        if position is None:
            continue
        image = reconstruction.images[image_id]
        source.append(np.asarray(image.projection_center(), np.float64))
        target.append(position)
        matched.append(name)
    if len(matched) < 3:
        raise SfmError(f"--align {options.align}: {len(matched)} registered image(s) have a known position; a similarity needs at least 3")
    fit = align_similarity(np.array(source), np.array(target), options.align_max_error, options.seed)
    quaternion_xyzw = _rotation_to_xyzw(fit["rotation"])
    sim = pycolmap.Sim3d(fit["scale"], pycolmap.Rotation3d(quaternion_xyzw), fit["translation"])
    reconstruction.transform(sim)
    residuals, inliers = fit["residuals"], fit["inliers"]
    return {
        "source": str(options.align),
        "matched": len(matched),
        "inliers": int(inliers.sum()),
        "outliers": [n for n, ok in zip(matched, inliers) if not ok],
        "threshold": fit["threshold"],
        "scale": fit["scale"],
        "target_from_sfm": fit["target_from_sfm"].tolist(),
        "residual_median": float(np.median(residuals[inliers])),
        "residual_mean": float(np.mean(residuals[inliers])),
        "residual_max": float(np.max(residuals[inliers])),
        "residual_median_all": float(np.median(residuals)),
    }


def _rotation_to_xyzw(R: np.ndarray) -> np.ndarray:
    from .geometry import rotmat_to_qvec

    w, x, y, z = rotmat_to_qvec(R)
    return np.array([x, y, z, w])


def _import(model_dir, database, root, profile, extractor, features_config, by_name, reconstruction, units, options):
    from dataclasses import asdict

    from .formats.colmap import DatabaseImage
    from .import_colmap import import_colmap
    from .map import local_descriptor_info

    rows = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.images[image_id]
        f = by_name[image.name]
        rows[image.name] = DatabaseImage(int(image_id), image.name, int(image.camera_id), f.keypoints, f.descriptors, f.sigmas)
    from .features import working_size

    first = next(iter(by_name.values()))
    working = working_size(first.width, first.height, extractor.working_scale(first.width, first.height))
    local = local_descriptor_info(extractor.descriptor_kind, extractor.descriptor_space(*working), asdict(features_config))
    freak = bool(profile.build.freak) and features_config.kind == "sift"  # FREAK describes SIFT keypoints (hierloc.build)
    built, stats = import_colmap(
        model_dir, database, root, profile, units=units, retrieval=options.retrieval, freak=freak, features=rows, local_descriptor=local
    )
    built.metadata["source"] = {"sfm_images": str(root), "colmap_model": str(model_dir), "database": str(database)}
    built.metadata.setdefault("build", {})["features"] = asdict(features_config)
    return built, stats


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


# --- the command line ----------------------------------------------------------------------------
def add_arguments(p) -> None:
    """``hierloc map build``'s SfM options (the verb's hook in :mod:`hierloc.cli`)."""
    g = p.add_argument_group("structure from motion (--sfm: no poses; extra [sfm], pycolmap)")
    g.add_argument("--sfm", action="store_true", help="reconstruct the poses from --images alone (pycolmap's incremental mapper)")
    g.add_argument(
        "--sfm-every", type=float, default=0.5, metavar="S", help="--bag ... --sfm: one image every S seconds of the topic (default 0.5)"
    )
    g.add_argument("--single-camera", action="store_true", help="unknown intrinsics shared by every image, refined (the default)")
    g.add_argument("--camera-per-image", action="store_true", help="unknown intrinsics, one camera per image (mixed cameras)")
    g.add_argument("--sequential", type=int, default=0, metavar="K", help="also match each image with the K next in name order")
    g.add_argument(
        "--retrieval-pairs",
        type=int,
        default=20,
        metavar="K",
        help="above --exhaustive-max: pairs with each image's K nearest by global descriptor",
    )
    g.add_argument(
        "--exhaustive-max",
        type=int,
        default=41,
        metavar="N",
        help="match every pair up to N images (default 41: fewer pairs than 20 retrieval pairs each)",
    )
    g.add_argument(
        "--min-pair-matches",
        type=int,
        default=30,
        metavar="M",
        help="pairs with fewer matches are not verified, nor pairs with fewer inliers mapped (default 30)",
    )
    g.add_argument("--max-images", type=int, default=None, metavar="N", help="at most N images, evenly spaced in name order")
    g.add_argument("--resume", action="store_true", help="continue from the kept database (WORK: OUT.sfm, or --work)")
    g.add_argument("--align", default=None, help="known positions: a TUM trajectory, a COLMAP model folder, or a csv of 'name x y z'")
    g.add_argument(
        "--align-max-error",
        type=float,
        default=None,
        help="alignment inlier threshold in the positions' units (default: 5%% of their spread)",
    )
    g.add_argument("--all-models", action="store_true", help="write every model the mapper makes (OUT, OUT-1, ...), not only the largest")


def _check_arguments(args) -> None:
    numbers = {
        "--sequential": (args.sequential, 0),
        "--retrieval-pairs": (args.retrieval_pairs, 1),
        "--exhaustive-max": (args.exhaustive_max, 2),
        "--min-pair-matches": (args.min_pair_matches, 0),
    }
    for flag, (value, least) in numbers.items():
        if value < least:
            raise SfmError(f"{flag} {value}: must be >= {least}")
    if args.colmap:
        raise SfmError("--sfm reconstructs the poses: give --images, not --colmap")
    if args.single_camera and (args.camera or args.calibration or args.camera_per_image):
        raise SfmError("--single-camera (unknown, shared intrinsics) excludes --camera, --calibration and --camera-per-image")
    if args.camera and args.calibration:
        raise SfmError("give the known intrinsics once: --camera or --calibration")
    if not args.sfm_every > 0:
        raise SfmError(f"--sfm-every {args.sfm_every}: must be > 0 seconds")
    if args.align_max_error is not None and not args.align_max_error > 0:
        raise SfmError(f"--align-max-error {args.align_max_error}: must be > 0")
    # The reconstruction runs in this process (pycolmap's matcher and mapper use every core themselves):
    # the executor flags of the known-pose builds would be accepted and ignored, so they are refused.
    given = [flag for flag, value in (("--workers", args.workers), ("--ray-address", args.ray_address)) if value is not None]
    if args.executor != "local":
        given.append(f"--executor {args.executor}")
    if given:
        raise SfmError(f"--sfm runs in this process (pycolmap uses every core itself): {', '.join(given)} not with --sfm")


def model_out_path(out, index: int) -> Path:
    """Where model ``index`` of ``--all-models`` goes: OUT for the largest, then OUT-1, OUT-2, ..."""
    out = Path(out)
    return out if index == 0 else out.parent / f"{out.name}-{index}"


def cmd_build_sfm(args, profile) -> int:
    """``hierloc map build --sfm``; ``profile``: the build's (``--profile`` with ``--freak``)."""
    from .map import check_can_save
    from .map.model import check_not_degenerate
    from .sources import camera_from_args

    _check_arguments(args)
    import_pycolmap()  # before any work: the message names the extra
    camera = camera_from_args(args.camera, args.calibration) if (args.camera or args.calibration) else None
    check_can_save(args.out)
    images, bag_source = args.images, None
    if args.bag:  # a bag without poses (issue 21 item 5): its images, one every --sfm-every seconds
        from .recording import write_bag_images

        if not args.image_topic or args.images or args.poses:
            raise SfmError("--bag ... --sfm: give --image-topic, and neither --images nor --poses (the poses are what SfM finds)")
        claim_work_dir(Path(args.work or default_work_dir(args.out)))  # before a bag image is written there
        images = Path(args.work or default_work_dir(args.out)) / "images"
        if images.is_dir() and not args.resume:  # an earlier bag's images would join this one's
            shutil.rmtree(images)
        _, camera, bag_source = write_bag_images(
            args.bag, args.image_topic, images, args.sfm_every, args.camera_info_topic, camera, profile.features.max_image_pixels
        )
    elif not args.images:
        raise SfmError("--sfm: give --images DIR (or --bag BAG --image-topic T)")
    options = SfmOptions(
        camera=camera,
        camera_per_image=args.camera_per_image,
        sequential=args.sequential,
        retrieval_pairs=args.retrieval_pairs,
        exhaustive_max=args.exhaustive_max,
        min_pair_matches=args.min_pair_matches,
        max_images=args.max_images,
        image_list=args.image_list,
        resume=args.resume,
        align=args.align,
        align_max_error=args.align_max_error,
        all_models=args.all_models,
        work_dir=args.work,
        units=args.units,
        retrieval=not args.no_retrieval,
    )
    models = build_sfm_maps(images, profile, options, out=args.out)
    for index, model in enumerate(models):
        path = model_out_path(args.out, index)
        check_can_save(path)
        check_not_degenerate(model.map, path)  # no build writes an empty or degenerate map (issue 28)
        if bag_source is not None:
            model.map.metadata["source"] = bag_source
        model.map.save(path)
        print_report(model.report, path)
    return 0


def print_report(report: dict, path) -> None:
    """The build's summary on stdout (also in the manifest's ``metadata.sfm``)."""
    print(f"map written to {path}")
    print(f"  registered: {report['registered']}/{report['images']} images (model {report['model'] + 1} of {report['models']})")
    if report["unregistered"]:
        print(f"  unregistered: {', '.join(report['unregistered'])}")
    if report["unreadable"]:
        print(f"  unreadable (skipped): {', '.join(u['name'] for u in report['unreadable'])}")
    print(f"  points: {report['sfm_points']}, mean track length {report['sfm_mean_track_length']:.2f}")
    print(f"  mean reprojection error: {report['sfm_mean_reprojection_error_px']:.3f} px")
    for other in report["other_models"]:
        print(f"  model {other['model'] + 1} (not this map): {len(other['images'])} images: {', '.join(other['images'][:20])}")
    alignment = report.get("alignment")
    if alignment:
        print(
            f"  aligned to {alignment['source']}: {alignment['inliers']}/{alignment['matched']} inliers, scale {alignment['scale']:.6g}, "
            f"residual median {alignment['residual_median']:.4g} (max {alignment['residual_max']:.4g})"
        )
    else:
        print("  units: arbitrary (no --align): distances in this map are unscaled")
    print("  time: " + ", ".join(f"{k} {v:.1f}" for k, v in report["stage_s"].items()) + f", total {report['build_time_s']:.1f} s")


def info_summary(m) -> dict | None:
    """The SfM record ``hierloc map info`` prints (``metadata.sfm``, less the stage times), or None."""
    sfm = m.metadata.get("sfm")
    if not isinstance(sfm, dict):
        return None
    keys = ("registered", "images", "unregistered", "models", "sfm_points", "sfm_mean_track_length", "sfm_mean_reprojection_error_px")
    summary = {k: sfm[k] for k in keys if k in sfm}
    summary["unreadable"] = [u.get("name") for u in sfm.get("unreadable") or []]
    summary["other_models"] = [len(o.get("images") or []) for o in sfm.get("other_models") or []]
    alignment = sfm.get("alignment")
    if alignment:
        summary["alignment"] = {k: alignment.get(k) for k in ("source", "matched", "inliers", "scale", "residual_median", "residual_max")}
    return summary


def info_lines(m) -> list[str]:
    """What ``hierloc map info`` adds for an SfM map (warnings on stderr)."""
    lines = []
    if m.units == "arbitrary":
        lines.append("units are arbitrary (an SfM map built without --align): distances are unscaled")
    sfm = m.metadata.get("sfm") or {}
    if sfm.get("unregistered"):
        lines.append(f"{len(sfm['unregistered'])} image(s) did not register (no map there): {', '.join(sfm['unregistered'])}")
    return lines


__all__ = ["SfmError", "SfmOptions", "align_similarity", "build_sfm_maps", "list_images", "read_positions", "select_pairs", "umeyama"]
