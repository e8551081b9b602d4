"""The paper's Direct+FREAK baseline: the query's binary descriptors against every map point.

Sarlin et al. 2018 (Table 1, 20.1 % recall) compare the hierarchical localizer with direct
2D-3D matching of FREAK descriptors against the whole map, with no prior frames and no places.
Pipeline per frame:

1. SIFT keypoints of the query (:class:`hierloc.features.SiftExtractor`, the profile's working
   resolution, the same detector as the localizer);
2. FREAK at those keypoints with :func:`hierloc.features.freak.compute_freak`, the function that made the
   map's ``points_freak``, on the same working image; keypoints whose pattern leaves the image
   get no descriptor and are not matched;
3. the two nearest map points in Hamming distance through :class:`hierloc.eval.freak_index.FreakIndex`
   (FLANN LSH; it does not scan every point per query feature), and Lowe's ratio test on them;
4. covisibility filtering, as maplab does after its descriptor search: every match votes for the
   keyframes that observe its point; the ``max_voted_keyframes`` most-voted keyframes are grouped
   into places by :class:`hierloc.localize.clustering.Clusterer` (keyframes sharing points), and the matches
   whose point lies in a place are that place's candidate set, largest first;
5. PnP-RANSAC + refinement (:func:`hierloc.localize.pose.estimate_pose`, the profile's ``pose``) on each
   candidate set in turn (at most ``max_places``) until one gives a valid pose.

How close this is to maplab's (the paper's Direct+FREAK): maplab projects FREAK into a learned
low-dimensional real space and searches an inverted multi-index with product quantization,
keeps k nearest neighbours per feature without a ratio test, then filters by covisibility and
runs P3P-RANSAC. Here: the raw 512 bits, LSH, two neighbours and the ratio test, the same kind
of covisibility filter, the same P3P-RANSAC as the other methods. Same family of method (direct
2D-3D search with an index, then covisibility), not a port; its accuracy and cost differ with
the projection and the quantizer, which we do not have (maplab trains them on its own data).

Timings use the localizer's profiler keys: ``features`` (SIFT *and* FREAK: both are the
feature stage of this baseline), ``matching``, ``pnp`` and ``total``.

Brute-force Hamming search is a numba kernel, popcount over 64-bit words (LLVM turns the
bit-trick into ``popcnt`` / ``vpopcntq``), queries spread over the cores. Measured here (2
cores, 2,000 queries, nearest two, median of 3): 36 / 200 / 388 ms at 5k / 20k / 50k points,
against 77 / 310 / 829 ms for ``cv2.BFMatcher(NORM_HAMMING).knnMatch(k=2)``, same distances.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..features import SiftExtractor
from ..features.freak import FREAK_BYTES, compute_freak, create_freak
from ..images import to_grayscale
from ..localize.clustering import Clusterer
from ..localize.localizer import Result
from ..localize.pose import estimate_pose
from ..profiler import Profiler
from .freak_index import FreakIndex, FreakIndexConfig, hamming_two_nearest


@dataclass
class DirectFreakConfig:
    # Lowe's ratio on Hamming distances (integers: best and second often tie, and a tie is
    # ambiguous, so the test is a strict "<"). 0.9 gave more matches but no more localized
    # queries on templering (24/24 either way), with lower inlier ratios for RANSAC.
    ratio: float = 0.8
    index: FreakIndexConfig = field(default_factory=FreakIndexConfig)
    covisibility: bool = True  # False: PnP on all ratio-test matches at once
    max_voted_keyframes: int = 20  # keyframes kept from the vote before clustering (2 x N)
    max_places: int = 3


class DirectFreakLocalizer:
    """``DirectFreakLocalizer(map, profile).localize(image, camera) -> hierloc.localize.localizer.Result``."""

    def __init__(self, map, profile, config: DirectFreakConfig | None = None, warm_up: bool = True):
        if not map.has("points_freak"):
            where = f" {map.path}" if getattr(map, "path", None) else ""
            raise ValueError(
                f"map{where} has no points_freak (FREAK descriptors per 3D point), which Direct+FREAK "
                "matches against; rebuild it with FREAK (hierloc map build, BuildConfig.freak=True)"
            )
        self.map = map
        self.profile = profile
        self.config = config or DirectFreakConfig()
        self.extractor = SiftExtractor(profile.features)
        self.freak = create_freak()
        self.profiler = Profiler(profile.profiler.window)
        # One contiguous in-memory copy: a memory-mapped map would page in on every frame.
        self._points_freak = np.ascontiguousarray(map.points_freak, dtype=np.uint8)
        if self._points_freak.shape[1:] != (FREAK_BYTES,):
            raise ValueError(f"points_freak must be Px{FREAK_BYTES} bytes, got {self._points_freak.shape}")
        self._points_xyz = np.ascontiguousarray(map.points_xyz, dtype=np.float64)
        self.index = FreakIndex(self._points_freak, self.config.index)
        self.clusterer = Clusterer(map, max(int(self.config.max_voted_keyframes), 1))
        if warm_up:  # compile (or load from the cache) before the first frame is timed
            probe = np.zeros((2, FREAK_BYTES), dtype=np.uint8)
            hamming_two_nearest(probe, probe)
            self.clusterer.warm_up()

    def match(self, query_freak: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ratio-test survivors: (query row, map point), int64 each."""
        nearest, best, second = self.index.two_nearest(query_freak)
        keep = (nearest >= 0) & (best < self.config.ratio * second)
        query_index = np.flatnonzero(keep)
        return query_index, nearest[query_index]

    def covisible_sets(self, point_index: np.ndarray) -> list[np.ndarray]:
        """Indices into the matches, one array per covisible place, most matches first."""
        if not self.config.covisibility or len(point_index) == 0:
            return [np.arange(len(point_index))]
        map = self.map
        indptr = map.point_obs_indptr
        starts, ends = indptr[point_index], indptr[point_index + 1]
        observers = np.concatenate([map.point_obs_keyframe[a:b] for a, b in zip(starts, ends)]) if len(starts) else []
        votes = np.bincount(np.asarray(observers, dtype=np.int64), minlength=map.num_keyframes)
        voted = np.flatnonzero(votes)
        voted = voted[np.argsort(-votes[voted], kind="stable")][: self.config.max_voted_keyframes]
        sets = []
        for place in self.clusterer(voted.astype(np.int32)):
            members = np.flatnonzero(np.isin(point_index, place.point_indices))
            if len(members):
                sets.append(members)
        sets.sort(key=len, reverse=True)
        return sets[: self.config.max_places]

    def localize(self, image: np.ndarray, camera) -> Result:
        if camera is None:
            raise ValueError("localize() needs the query camera (intrinsics of the image given)")
        profiler = self.profiler
        profiler.begin_frame()
        config = self.profile.pose
        with profiler.stage("features"):
            gray = to_grayscale(image)
            # Resize first, exactly as the map builder does, so FREAK sees the image SIFT saw.
            gray = self.extractor.resize_to_working(gray)
            features = self.extractor(gray, camera)
            freak_descriptors, valid = compute_freak(self.freak, gray, features.keypoints, features.scales)
            described = np.flatnonzero(valid)
        num_matches = 0
        tried = 0
        reason = ""
        estimate = None
        sets = []
        if len(features) == 0:
            reason = "no keypoints in the query image"
        elif len(described) == 0:
            reason = "no FREAK descriptor in the query image (every keypoint too close to the border)"
        else:
            with profiler.stage("matching"):
                rows, point_index = self.match(freak_descriptors[described])
                query_index = described[rows]
            with profiler.stage("clustering"):
                sets = self.covisible_sets(point_index)
            tried = 0
            num_matches = len(query_index)
            for place, members in enumerate(sets):
                tried += 1
                num_matches = len(members)
                if num_matches < config.min_inliers:
                    reason = f"place {place}: {num_matches} matches (< {config.min_inliers})"
                    break  # sorted by size: the next places have fewer
                with profiler.stage("pnp"):
                    estimate = estimate_pose(
                        features.keypoints[query_index[members]],
                        self._points_xyz[point_index[members]],
                        features.camera,
                        config,
                    )
                if estimate.success:
                    break
                reason = f"place {place}: {estimate.reason}"
        profiler.end_frame()
        timings = profiler.frame_ms()
        no_prior = np.zeros(0, dtype=np.int32)
        places_found = len(sets)
        # No prior frames: the places come from the matches' votes; epsilon 0 (LSH has none).
        found = estimate is not None and estimate.success
        return Result(
            success=found,
            world_from_camera=estimate.world_from_camera if found else None,
            camera_from_world=estimate.camera_from_world if found else None,
            num_inliers=estimate.num_inliers if found else 0,
            num_matches=num_matches,
            places_found=places_found,
            places_tried=tried,
            prior_frames=no_prior,
            timings=timings,
            num_prior_frames=0,
            epsilon=0.0,
            reason="" if found else (reason or "no valid pose"),
            num_keypoints=len(features),
            place=tried - 1 if found else -1,
        )
