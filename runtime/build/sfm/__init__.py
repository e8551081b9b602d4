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
   :func:`hierloc.build.pairs.match_ratio_mutual`, ``build.ratio``), written into the database;
5. verification and mapping by pycolmap (``verify_matches``, ``incremental_mapping``); known
   intrinsics (``--camera``, ``--calibration``) are held fixed, unknown ones refined (one shared
   camera, or one per image with ``--camera-per-image``);
6. optionally ``--align FILE``: a robust similarity from the model's camera centres to known
   positions (:func:`align_similarity`), applied to the reconstruction; recorded in the manifest;
7. the hierloc map: the reconstruction written as a COLMAP model and converted by
   :func:`hierloc.build.import_colmap.import_colmap` (one path for every COLMAP model), with the
   in-memory features.

The largest model becomes the map; the others are listed by image name (``--all-models`` writes
each as its own map). Without ``--align`` the map's units are ``arbitrary``.
"""

from .align import align_similarity, read_positions, umeyama
from .cli import add_arguments, cmd_build_sfm, info_lines, info_summary, model_out_path, print_report
from .driver import build_sfm_maps, global_descriptors, select_pairs
from .images import IMAGE_SUFFIXES, list_images
from .options import MIN_IMAGES, SFM_EXTRA, VERIFY_MAX_TRIALS, SfmError, SfmModel, SfmOptions, import_pycolmap
from .work import (  # noqa: F401 (the tests read the features cache)
    WORK_ENTRIES,
    WORK_MARKER,
    _ImageFeatures,
    _load_features,
    _save_features,
    claim_work_dir,
    clear_work_dir,
    default_work_dir,
    extract_features,
)

__all__ = [
    "IMAGE_SUFFIXES",
    "MIN_IMAGES",
    "SFM_EXTRA",
    "VERIFY_MAX_TRIALS",
    "WORK_ENTRIES",
    "WORK_MARKER",
    "SfmError",
    "SfmModel",
    "SfmOptions",
    "add_arguments",
    "align_similarity",
    "build_sfm_maps",
    "claim_work_dir",
    "clear_work_dir",
    "cmd_build_sfm",
    "default_work_dir",
    "extract_features",
    "global_descriptors",
    "import_pycolmap",
    "info_lines",
    "info_summary",
    "list_images",
    "model_out_path",
    "print_report",
    "read_positions",
    "select_pairs",
    "umeyama",
]
