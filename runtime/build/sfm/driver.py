"""The SfM stages on pycolmap (:func:`build_sfm_maps`): features, pairs, matching, verification,
mapping, alignment and the hierloc map."""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import numpy as np

from ...log import Progress, get_logger
from .align import align_similarity, read_positions
from .options import MIN_IMAGES, VERIFY_MAX_TRIALS, SfmError, SfmModel, SfmOptions, import_pycolmap
from .work import (
    _extractor,
    _image_digest,
    _ImageFeatures,
    _load_features,
    _open_work,
    _save_features,
    _set_state,
    _state,
    extract_features,
)

logger = get_logger("sfm")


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
    from ...images import read_image
    from ...localize.retrieval import GlobalDescriptorModel

    try:
        model = GlobalDescriptorModel(profile.retrieval)
    except FileNotFoundError as error:
        logger.warning("no retrieval model (%s): every pair of the %d images is matched", error, len(names))
        return None
    out = np.empty((len(names), model.dim), np.float32)
    for i, name in enumerate(names):
        out[i] = model(read_image(root / name, profile.features.max_image_pixels))
    return out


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


def build_sfm_maps(images_dir, profile=None, options: SfmOptions | None = None, out=None) -> list[SfmModel]:
    """Structure from motion on the images of ``images_dir`` -> hierloc maps, the largest model
    first (only it, unless ``options.all_models``). ``out`` names the default work folder
    (``OUT.sfm``: the COLMAP database, the features and the models, kept for ``--resume``)."""
    from ...config import load_profile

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
    from ..pairs import match_ratio_mutual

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
    from ...features import camera_for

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
    from ...geometry import rotmat_to_qvec

    w, x, y, z = rotmat_to_qvec(R)
    return np.array([x, y, z, w])


def _import(model_dir, database, root, profile, extractor, features_config, by_name, reconstruction, units, options):
    from dataclasses import asdict

    from ...formats.colmap import DatabaseImage
    from ..import_colmap import import_colmap
    from ...map import local_descriptor_info

    rows = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.images[image_id]
        f = by_name[image.name]
        rows[image.name] = DatabaseImage(int(image_id), image.name, int(image.camera_id), f.keypoints, f.descriptors, f.sigmas)
    from ...features import working_size

    first = next(iter(by_name.values()))
    working = working_size(first.width, first.height, extractor.working_scale(first.width, first.height))
    local = local_descriptor_info(extractor.descriptor_kind, extractor.descriptor_space(*working), asdict(features_config))
    freak = bool(profile.build.freak) and features_config.kind == "sift"  # FREAK describes SIFT keypoints (hierloc.build.builder)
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
