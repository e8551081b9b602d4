"""The SfM work folder: its marker, its state file, and the per-image features cache that ``--resume``
reads back."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...log import get_logger
from .align import read_positions
from .images import list_images
from .options import SfmError

logger = get_logger("sfm")


@dataclass
class _ImageFeatures:
    name: str
    width: int
    height: int
    keypoints: np.ndarray  # float64 Nx2, pixels of the image (COLMAP's convention = hierloc's)
    descriptors: np.ndarray  # the profile's kind
    sigmas: np.ndarray  # float64 N, COLMAP's keypoint scale (half OpenCV's size) in image pixels


# --- stage 2: features ---------------------------------------------------------------------------
def _extractor(profile):
    from ...features import make_extractor

    features = profile.map_features()  # as hierloc.build.builder: build.resize_max, build.contrast_threshold
    return make_extractor(features, profile.retrieval), features


def extract_features(root: Path, name: str, extractor, max_pixels: int) -> _ImageFeatures:
    """The profile's local features of one image, keypoints in the image's own pixels."""
    from ...images import read_image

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
    from ...atomic import write_npz_atomic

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


def _state(work: Path) -> dict:
    path = work / "state.json"
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def _set_state(work: Path, **values) -> None:
    from ...atomic import write_json_atomic

    write_json_atomic(work / "state.json", {**_state(work), **values})


def default_work_dir(out) -> Path:
    out = Path(out)
    return out.parent / f"{out.name}.sfm"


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
    from ...atomic import write_json_atomic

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
