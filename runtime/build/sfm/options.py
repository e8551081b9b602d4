"""The SfM build's options, errors and result types, and the pycolmap import (the ``[sfm]`` extra)."""

from __future__ import annotations

from dataclasses import dataclass, field

SFM_EXTRA = "structure from motion needs pycolmap, the [sfm] extra: pip install 'hierloc[sfm]' (x86_64 only)"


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
class SfmModel:
    """One map made by :func:`build_sfm_maps` with its report."""

    map: object
    stats: dict
    report: dict = field(default_factory=dict)
