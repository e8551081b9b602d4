"""Typed configuration: a profile is a set of dataclasses loaded from ``profiles/*.yaml``.

``load_profile("default")`` reads the profile shipped with hierloc; a path reads a user's file.
A profile may name ``base: OTHER`` to start from another profile and override a few keys.
Unknown keys, wrong types and out-of-range values are refused with the file and key named.
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal

from .safe_yaml import YamlRefused, load_yaml


class ProfileError(ValueError):
    """A profile file is missing, is not valid YAML, or has a wrong key or value."""


#: Largest profile file read (bytes) and longest error message (characters).
MAX_PROFILE_BYTES = 1 << 20
MAX_MESSAGE_CHARS = 600
#: Deepest chain of ``base:`` profiles.
MAX_BASE_DEPTH = 8


def _num(default, low, high, *, above: bool = False, below: bool = False):
    """A numeric field with its valid range [low, high] (finite: every number has one); ``above`` /
    ``below``: the bound itself is excluded ((low, high] / [low, high)). The range is the field's
    only check: ``validate`` methods keep the rules between fields."""
    return field(default=default, metadata={"range": (low, high), "open": (above, below)})


def _short(value, limit: int = 32) -> str:
    """A value from a file as an error shows it: its repr() when short ('ten', 1e+20), else only
    its type and size. An error names keys; it never dumps a file's contents."""
    if isinstance(value, (str, bytes, list, dict)):
        if len(value) > limit:
            return (
                f"a {type(value).__name__} of {len(value)} items" if not isinstance(value, str) else f"a string of {len(value)} characters"
            )
    elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**limit:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= limit else f"a {type(value).__name__} ({len(text)} characters)"


def _cap(message: str) -> str:
    return message if len(message) <= MAX_MESSAGE_CHARS else message[: MAX_MESSAGE_CHARS - 20] + " ... (cut short)"


FeatureKind = Literal["sift", "xfeat"]
PriorSource = Literal["retrieval", "oracle", "all"]
PlacePolicy = Literal["paper", "grown"]  # localizer.places: hierloc.clustering.make_clusterer
PLACE_POLICIES = typing.get_args(PlacePolicy)


@dataclass
class FeaturesConfig:
    kind: FeatureKind = "sift"  # sift (OpenCV) | xfeat (ONNX, runs on the accelerator when there is one)
    max_keypoints: int = _num(2000, 1, 100_000)
    resize_max: int = _num(640, 64, 16384)  # longer image side the query is resized to (intrinsics follow)
    # refuse images above this many pixels before decoding (a 30000x30000 PNG needs 2 GB); 16 MP
    # leaves a Jetson's shared memory for the rest while taking any camera a robot carries
    max_image_pixels: int = _num(1 << 24, 1, 1 << 30)
    # sift only
    contrast_threshold: float = _num(0.02, 1e-6, 1.0)
    edge_threshold: float = _num(10.0, 1.0, 1000.0)
    root_sift: bool = True  # RootSIFT (issue 8, option 2: templering R@5mm 0.83 -> 0.92); the map records it
    threads: int = _num(0, 0, 1024)  # cv2.setNumThreads for SIFT; 0: 1 beside the network (concurrent), else OpenCV's default
    # xfeat only: "default" = the shipped models/xfeat_WxH.onnx for the working size, or a path;
    # the graph runs under the retrieval section's providers (one policy, one TensorRT cache)
    xfeat_model: str = "default"
    detection_threshold: float = _num(0.05, 0.0, 1.0, above=True, below=True)  # the reference's; a keypoint score (softmax)
    xfeat_subpixel: bool = False  # refine keypoints on the heatmap (3x3 centroid, <= 0.5 px); off: the reference's
    # the network input over the working image (then the largest multiples of 32): XFeat's keypoints
    # and descriptors are 8-pixel cells of its input, so a larger input sees finer structure; the
    # reference's multi-scale XFeat* takes 80 % of its features at 1.3x. Keypoints stay in working pixels.
    xfeat_input_scale: float = _num(1.0, 0.25, 4.0)

    def validate(self) -> None:
        # XFeat descriptors are not SIFT's: a RootSIFT setting inherited from a base profile
        # (default has it) would be silently ignored, and the map records what really ran
        _check(
            not (self.kind == "xfeat" and self.root_sift),
            "root_sift applies to SIFT only: set features.root_sift: false with kind: xfeat (as profiles/xfeat.yaml does)",
        )


@dataclass
class RetrievalConfig:
    model: str = "default"  # path to an .onnx, or "default": the student shipped in models/
    providers: list[Literal["tensorrt", "cuda", "cpu"]] = field(default_factory=lambda: ["tensorrt", "cuda", "cpu"])
    threads: int = _num(1, 0, 256)  # one core for the network, one for the local features beside it (0: onnxruntime's default)
    num_prior_frames: int = _num(10, 1, 1000)  # the paper's N
    pca_dim: int = _num(512, 1, 65536)
    # PCA whitening fitted on the map's keyframes (power p: 0 plain PCA, 1 full whitening) and its
    # shrinkage (x the largest variance); applied when the map's descriptors are made (issue 32)
    whitening: float = _num(1.0, 0.0, 1.0)
    whitening_shrinkage: float = _num(0.001, 0.0, 1.0)
    # A second prior from the frame's own local features (hierloc.votes, issue 32): "votes" fuses the
    # network's fusion_candidates best with the keyframes the keypoints vote for through the map's
    # vocabulary (reciprocal rank fusion, fusion_weight the votes' share); "none": the network alone.
    fusion: Literal["none", "votes"] = "none"
    fusion_weight: float = _num(0.5, 0.0, 1.0)
    fusion_candidates: int = _num(50, 1, 100_000)
    # Geometric re-ranking of the network's rerank_candidates best once the frame's features exist
    # (hierloc.votes.GeometricRerank, issue 32): "pose": the keypoints matched through the map's
    # vocabulary to the candidates' points, one P3P RANSAC (rerank_iterations, pose.reprojection_error_px)
    # and the candidates ordered by that pose as the oracle orders keyframes; "inliers": one RANSAC a
    # candidate, ordered by its inliers; "none": the network's order. After the fusion when both are on.
    rerank: Literal["none", "pose", "inliers"] = "pose"
    rerank_candidates: int = _num(50, 1, 100_000)
    rerank_iterations: int = _num(300, 1, 1_000_000)
    tensorrt_fp16: bool = True
    tensorrt_cache_dir: str = "~/.cache/hierloc/tensorrt"
    tensorrt_workspace_mb: int = _num(1024, 1, 1 << 20)
    # global search: exact up to this many keyframes; above, the first coarse_dim PCA dims
    # shortlist `shortlist` keyframes, re-ranked on all dims (a full pass is memory-bound)
    exhaustive_max_keyframes: int = _num(20000, 0, 100_000_000)
    coarse_dim: int = _num(64, 1, 65536)
    shortlist: int = _num(1000, 1, 1_000_000)

    def validate(self) -> None:
        _check(len(self.providers) > 0, "providers must name at least one")


@dataclass
class MatchingConfig:
    epsilon: float = _num(3.0, 0.0, 100.0)  # the paper's approximation factor; 0 = exact nearest neighbours
    ratio: float = _num(0.8, 0.0, 1.0, above=True)  # Lowe's ratio test on descriptor distances
    max_place_points: int = _num(100_000, 1, 10_000_000)  # buffers are sized for this; larger places are truncated
    exact_points_per_check: int = _num(250, 0, 1_000_000)  # exact search when points <= this x FLANN checks (default.yaml)
    flann_trees: int = _num(4, 1, 64)  # randomized k-d trees of the approximate path (epsilon > 0)
    flann_checks_base: int = _num(256, 1, 1_000_000)  # approximate path: checks = base / (1 + epsilon)
    # Why each default is what it is (measured): docs/DECISIONS.md, by field.
    descriptors: Literal["medoid", "observations"] = "medoid"  # one descriptor per 3D point, or each prior keyframe's observations
    rule: Literal["ratio", "mutual"] = "mutual"  # Lowe's ratio test, or it and the point's nearest query must be this one
    blas_threads: int = _num(0, 0, 1024)  # threads of the exact search's BLAS; 0: 1 beside the network, else the library's
    # The map's vocabulary (match_words, points_word; hierloc.match_index), used when epsilon > 0:
    # each keypoint compared with the points of its index_words nearest words (0: never; exact search);
    # places with fewer than index_min_points points are matched exactly.
    index_words: int = _num(8, 0, 64)
    index_min_points: int = _num(1000, 0, 10_000_000)

    def validate(self) -> None:
        """Each field's range is its check (``_num``)."""


@dataclass
class PoseConfig:
    # Why each default is what it is (measured): docs/DECISIONS.md, by field.
    solver: Literal["p3p", "magsac", "usac"] = "usac"  # P3P RANSAC (the paper), USAC_MAGSAC, or PROSAC-ordered USAC in rounds
    reprojection_error_px: float = _num(12.0, 0.0, 100.0, above=True)  # RANSAC threshold, working-resolution pixels
    iterations: int = _num(10_000, 1, 1_000_000)  # cap over all rounds
    confidence: float = _num(0.9999, 0.0, 1.0, above=True, below=True)  # OpenCV asserts 0 < confidence < 1
    min_inliers: int = _num(12, 4, 100_000)
    refine: bool = True
    refine_anneal_px: float = _num(0.75, 0.0, 100.0)  # further LM fits on the inliers within T/2, T/4, ... down to this; 0: off
    round_iterations: int = _num(1000, 1, 1_000_000)  # usac: iterations per round (the clock is read between rounds)
    max_time_ms: float = _num(20.0, 0.0, 1e6)  # usac: time cap of one place's PnP (0: none); the frame deadline also applies

    def validate(self) -> None:
        """Each field's range is its check (``_num``)."""


@dataclass
class LocalizerConfig:
    prior: PriorSource = "retrieval"
    # Why each default is what it is (measured): docs/DECISIONS.md, by field.
    place_loop: Literal["first", "best", "pooled"] = "pooled"  # first valid place (the paper), best of all, or one PnP over all
    max_places: int = _num(0, 0, 10_000)  # 0: no limit
    accept_min_inliers: int = _num(12, 4, 100_000)  # a pose is accepted with this many inliers (and pose.min_inliers)
    accept_min_inlier_ratio: float = _num(0.0, 0.0, 1.0)  # ... and inliers / matches of at least this
    concurrent: bool = True  # run the retrieval network in a thread beside the local features (both release the GIL)
    fallback: Literal["none", "direct"] = "none"  # direct: every map point when every place failed, if the budget fits it
    direct_max_points: int = _num(0, 0, 100_000_000)  # direct first (no prior, no places) on maps of at most this many points
    places: PlacePolicy = "grown"  # paper: the prior frames' connected components; grown: grown through the covisibility graph
    place_points: int = _num(4000, 1, 10_000_000)  # grown: a place stops growing before it would exceed this many points
    place_max_keyframes: int = _num(80, 1, 1_000_000)  # grown: ... or when it holds this many keyframes
    # places ordered by a cheap check before the search: the query matched to each place's this many
    # most observed points (0: the retrieval's order; issue 32; no gain measured under pooled, see DECISIONS)
    place_check_points: int = _num(0, 0, 100_000)
    place_min_shared: int = _num(3, 1, 1_000_000)  # grown: a keyframe joins only if it sees >= this many of the place's points
    place_min_new_points: float = _num(0.3, 0.0, 1.0)  # grown: a keyframe adding fewer new observations than this share is skipped
    prior_candidates: int = _num(50, 0, 100_000)  # grown: frames retrieved to choose the N prior frames from (<= N: N)
    prior_min_new_points: float = _num(0.5, 0.0, 1.0)  # grown: a candidate with fewer new observations than this share is skipped

    def validate(self) -> None:
        """Each field's range or choices are its check."""


@dataclass
class GovernorConfig:
    enabled: bool = False
    frame_budget_ms: float = _num(451.0, 0.0, 600_000.0, above=True)  # the paper's total on a Jetson TX2
    recover_fraction: float = _num(0.8, 0.0, 1.0, above=True)  # climb back only if the richer setting is predicted under this share
    min_frames: int = _num(8, 1, 100_000)  # frames at a setting before the governor may climb to a richer one
    target_fraction: float = _num(0.9, 0.0, 1.0, above=True)  # a setting fits when its predicted (tail) cost is under this share
    window: int = _num(32, 1, 100_000)  # frames of measured/predicted ratios kept (per stage, and the frame's tail)
    tail_quantile: float = _num(0.9, 0.5, 1.0, below=True)  # predictions aim at this quantile of the frame time, not its median
    deadline: bool = True  # within a frame: stop trying places that cannot fit, cap RANSAC by time left
    device: str = ""  # the device cost model: a shipped one by name (profiles/devices/NAME.yaml) or a .yaml path

    def validate(self) -> None:
        _check(
            self.recover_fraction <= self.target_fraction,
            "recover_fraction must be <= target_fraction (hysteresis: climb only with margin)",
        )


@dataclass
class StreamConfig:
    """Issue 19, a camera stream (:mod:`hierloc.tracking`): track while it is safe, relocalize with
    the hierarchy when it is not. Speeds are metres and degrees per second of capture time."""

    enabled: bool = True  # serve tracks cameras and played sequences (the drop folder stays per-frame: serve --stream)
    retrieval_every: int = _num(10, 0, 1_000_000)  # the network runs as a background check every this many frames (0: never)
    retrieval_every_s: float = _num(0.0, 0.0, 86_400.0)  # ... or once this many seconds passed since it last ran (0: off)
    # the check on a tracked frame runs in a worker thread, its verdict taken when ready (true), or
    # the frame runs the hierarchy itself (false: the network on the frame's critical path)
    background_check: bool = True
    covisible_frames: int = _num(10, 1, 10_000)  # keyframes seeing the most of the last pose's inliers
    nearest_frames: int = _num(5, 0, 10_000)  # + keyframes nearest to the predicted pose (position, viewing direction)
    search_radius_px: float = _num(24.0, 1.0, 10_000.0)  # guided matching window around a point's predicted pixel
    # the tracking rung (issue 31): a tracked frame's keypoint budget and working resolution, each capped
    # by the frame's own setting (0: that setting); a tracked frame that fails extracts again at the full
    # setting to relocalize. 480 px: stream p50 1.66 -> 1.13x a plain SIFT on tum_rpy (docs/LATENCY.md)
    max_keypoints: int = _num(0, 0, 1_000_000)
    resize_max: int = _num(480, 0, 100_000)
    # the guided ratio test against every point of the 3 x 3 cells around the keypoint (cells of the
    # radius), not only those in its window: tum_rpy R@5cm 96.7 -> 97.5 % (120 queries, min_inliers 100, no second pass)
    ratio_neighbourhood: bool = True
    min_inliers: int = _num(100, 4, 100_000)  # fewer guided inliers: the full place search; fewer in the end: retrieval next frame
    refine_below_inliers: int = _num(300, 0, 100_000)  # guided matching again with the pose found when it had fewer inliers
    confirm: int = _num(3, 1, 100)  # successive agreeing poses that confirm a relocalization
    max_inconsistent: int = _num(3, 1, 100_000)  # frames without a consistent pose before the tracker drops its state
    max_speed: float = _num(20.0, 0.0, 1_000.0, above=True)  # m/s from the last consistent pose
    max_angular_speed: float = _num(180.0, 0.0, 100_000.0, above=True)  # deg/s off the motion model's predicted rotation
    max_deviation_m: float = _num(0.15, 0.0, 1_000.0)  # distance from the constant-velocity prediction (pose noise) ...
    max_acceleration: float = _num(5.0, 0.0, 1_000.0)  # ... + max_acceleration * dt^2 / 2 (m/s^2)
    frame_interval_s: float = _num(0.2, 0.0, 3_600.0, above=True)  # seconds between frames that carry no stamp
    # OpenCV threads (SIFT) of a process that tracks a stream, set once (hierloc.threads): most of its
    # frames run no network beside the features (0: the per-frame policy, one beside the network)
    tracking_threads: int = _num(2, 0, 1024)

    def validate(self) -> None:
        """Each field's range is its check."""


@dataclass(frozen=True)
class Knobs:
    """What one frame runs with: the paper's N and ε, the query's working resolution and keypoint
    budget, places tried, the RANSAC cap, stream overlap. From the profile (:meth:`of_profile`),
    the governor's rung (:meth:`GovernorSetting.to_knobs`) or the caller; ``Result.setting``."""

    num_prior_frames: int = 10
    epsilon: float = 3.0
    resize_max: int = 640
    max_keypoints: int = 2000
    max_places: int = 0  # 0: all
    pose_iterations: int = 10_000
    prior_overlap: bool = False

    @classmethod
    def of_profile(cls, profile) -> Knobs:
        """The profile's own knobs (what runs without a governor)."""
        return cls(
            num_prior_frames=int(profile.retrieval.num_prior_frames),
            epsilon=float(profile.matching.epsilon),
            resize_max=int(profile.features.resize_max),
            max_keypoints=int(profile.features.max_keypoints),
            max_places=int(profile.localizer.max_places),
            pose_iterations=int(profile.pose.iterations),
        )

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in KNOB_FIELDS}


#: The knobs' one order (reports, calibration tables, ``GovernorSetting.knobs``).
KNOB_FIELDS = tuple(f.name for f in dataclasses.fields(Knobs))


@dataclass
class GovernorSetting:
    """One candidate setting of the governor (a rung): its :class:`Knobs` (the first seven
    fields, flat as the device profiles write them) and what calibration measured for it."""

    num_prior_frames: int = 10  # the paper's N
    epsilon: float = 3.0  # the paper's ε
    resize_max: int = 640  # query working resolution (longer side, px): what moves SIFT's cost
    max_keypoints: int = 2000
    max_places: int = 0  # places tried at most (0: all)
    pose_iterations: int = 10_000  # RANSAC iteration cap
    # Stream overlap: the network of frame k runs beside all of frame k (SIFT, matching, PnP) and
    # frame k uses frame k-1's prior frames (the robot moved one frame since: measured in recall).
    prior_overlap: bool = False
    # measured at calibration (hierloc calibrate), medians over the calibration frames
    recall: float = 0.0  # the governor's order: the most accurate setting that fits wins
    keypoints: float = 0.0
    working_mpixels: float = 0.0
    places_tried: float = 1.0
    place_points: float = 0.0  # 3D points of a tried place
    matches: float = 0.0  # 2D-3D matches of a tried place
    pose_iterations_run: float = 0.0  # RANSAC iterations a PnP ran (early exits, time cap); 0: the cap
    total_ms: float = 0.0  # measured total p50 (for reports; predictions come from the model)

    def validate(self) -> None:
        _check(self.num_prior_frames > 0, "num_prior_frames must be > 0")
        _check(self.epsilon >= 0, "epsilon must be >= 0")
        _check(self.resize_max >= 64, "resize_max must be >= 64")
        _check(self.max_keypoints > 0, "max_keypoints must be > 0")
        _check(self.max_places >= 0, "max_places must be >= 0")
        _check(self.pose_iterations > 0, "pose_iterations must be > 0")
        _check(0 <= self.recall <= 1, "recall must be in [0, 1]")
        _check(
            min(self.keypoints, self.working_mpixels, self.place_points, self.matches, self.total_ms, self.pose_iterations_run) >= 0,
            "measured quantities must be >= 0",
        )
        _check(self.places_tried >= 0, "places_tried must be >= 0")

    def to_knobs(self) -> Knobs:
        return Knobs(**{name: getattr(self, name) for name in KNOB_FIELDS})

    def knobs(self) -> tuple:
        return tuple(getattr(self, name) for name in KNOB_FIELDS)


@dataclass
class MatchingCost:
    """Matching one place at one ε: ``base_ms + per_mpair_ms * keypoints * place_points / 1e6``."""

    epsilon: float = 3.0
    base_ms: float = 0.0
    per_mpair_ms: float = 0.0

    def validate(self) -> None:
        _check(self.epsilon >= 0, "epsilon must be >= 0")
        _check(self.base_ms >= 0 and self.per_mpair_ms >= 0, "matching costs must be >= 0")


@dataclass
class TrackingRung:
    """A stream's tracking rung as ``hierloc calibrate`` measured it (issue 31): the tracked frames'
    keypoint budget and working size (``stream.max_keypoints`` / ``stream.resize_max``, 0: the
    profile's) and guided window, their per-stage p50 costs (ms, tracked frames only) and the
    stream's recall (every frame, relocalizations included) on the calibration queries in order."""

    max_keypoints: int = 0
    resize_max: int = 0
    search_radius_px: float = 24.0
    features_ms: float = 0.0
    matching_ms: float = 0.0
    pnp_ms: float = 0.0
    total_ms: float = 0.0  # p50 over every frame of the stream (tracked and relocalized)
    recall: float = 0.0
    tracked_share: float = 0.0

    def validate(self) -> None:
        _check(min(self.max_keypoints, self.resize_max) >= 0, "max_keypoints and resize_max must be >= 0 (0: the profile's)")
        _check(self.search_radius_px > 0, "search_radius_px must be > 0")
        _check(min(self.features_ms, self.matching_ms, self.pnp_ms, self.total_ms) >= 0, "stage costs must be >= 0")
        _check(0 <= self.recall <= 1 and 0 <= self.tracked_share <= 1, "recall and tracked_share must be in [0, 1]")


@dataclass
class DeviceConfig:
    """A cost model of this device, per stage (ms), fitted by ``hierloc calibrate``.

    * front (network beside the local features when ``concurrent``, else after them):
      ``features = features_base_ms + features_per_mpixel_ms * working_mpixels + features_per_kkeypoint_ms * keypoints / 1e3``,
      ``network_ms + global_search_ms``;
    * ``clustering_ms`` per frame;
    * per place tried: matching (:class:`MatchingCost` of the nearest ε) and
      ``pnp = pnp_base_ms + pnp_per_mmatch_iteration_ms * matches * iterations / 1e6``.
    """

    name: str = ""
    source: str = ""  # how and where it was measured (or the reference it was copied from)
    reference_only: bool = False  # a published table, not measured on this device
    concurrent: bool = True
    network_ms: float = 0.0
    global_search_ms: float = 0.0
    features_base_ms: float = 0.0
    features_per_mpixel_ms: float = 0.0
    features_per_kkeypoint_ms: float = 0.0
    clustering_ms: float = 0.0
    matching: list[MatchingCost] = field(default_factory=list)
    pnp_base_ms: float = 0.0
    pnp_per_mmatch_iteration_ms: float = 0.0
    settings: list[GovernorSetting] = field(default_factory=list)
    # the stream's tracking rungs measured here (optional: device files written before them load)
    tracking_rungs: list[TrackingRung] = field(default_factory=list)

    def validate(self) -> None:
        costs = (
            self.network_ms,
            self.global_search_ms,
            self.features_base_ms,
            self.features_per_mpixel_ms,
            self.features_per_kkeypoint_ms,
            self.clustering_ms,
            self.pnp_base_ms,
            self.pnp_per_mmatch_iteration_ms,
        )
        _check(min(costs) >= 0, "stage costs must be >= 0")
        for i, cost in enumerate(self.matching):
            try:
                cost.validate()
            except ProfileError as error:
                raise ProfileError(f"matching[{i}].{error}") from None
        for i, setting in enumerate(self.settings):
            try:
                setting.validate()
            except ProfileError as error:
                raise ProfileError(f"settings[{i}].{error}") from None
        knobs = [s.knobs() for s in self.settings]
        _check(len(set(knobs)) == len(knobs), "settings: two settings have the same knobs")
        for i, rung in enumerate(self.tracking_rungs):
            try:
                rung.validate()
            except ProfileError as error:
                raise ProfileError(f"tracking_rungs[{i}].{error}") from None


@dataclass
class ProfilerConfig:
    window: int = _num(512, 1, 1_000_000)  # frames kept in the ring buffer

    def validate(self) -> None:
        """Each field's range is its check."""


@dataclass
class BuildConfig:
    """Map building from known poses (``hierloc map build``, ``import-kapture``): the ``build:``
    section of a profile."""

    resize_max: int | None = _num(None, 64, 16384)  # longer side for map features; None: the profile's (query) size
    num_pairs: int = _num(5, 1, 1000)  # nearest keyframes matched per keyframe (10: same accuracy, 2x the time)
    max_view_angle_deg: float = _num(60.0, 0.0, 180.0)  # optical axes further apart than this do not overlap
    num_wide_pairs: int = _num(5, 0, 1000)  # more partners per keyframe chosen for triangulation angle (docs/DECISIONS.md)
    wide_pair_angle_deg: float = _num(4.0, 0.0, 90.0)  # ... the angle their baseline should make at the scene depth
    min_view_overlap: float = _num(0.5, 0.0, 1.0)  # fraction of a keyframe's view the partner sees (far points)
    ratio: float = _num(0.8, 0.0, 1.0)  # Lowe's ratio (on L2 distances)
    epipolar_px: float = _num(2.0, 0.0, 100.0)  # Sampson distance to the known epipolar geometry
    max_reprojection_px: float = _num(2.0, 0.0, 100.0)  # per observation, at the working resolution
    min_triangulation_angle_deg: float = _num(1.5, 0.0, 90.0)  # the widest pair of rays of a point
    refine_iterations: int = _num(3, 0, 100)  # Gauss-Newton steps per triangulation
    max_points_per_track: int = _num(3, 0, 100)  # points per track from its best two-view samples; 0: one DLT over all
    triangulation_samples: int = _num(100, 1, 100000)  # two-view samples tried per point (all pairs below this)
    freak: bool = False  # FREAK per point (points_freak): evaluation maps of the Direct+FREAK baseline only (map build --freak)
    observation_descriptors: bool = True  # every observation's descriptor (keyframe_obs_descriptor), for matching.descriptors: observations
    match_words: int = _num(256, 0, 65536)  # the matching vocabulary's words (hierloc.match_index); 0: none (exact matching)
    # XFeat only: each point also described with its keyframes shrunk by these factors (docs/DECISIONS.md)
    descriptor_scales: list[float] = field(default_factory=list, metadata={"range": (0.25, 1.0)})
    # Keyframes chosen from a stream (a bag, an image folder with a trajectory; issue 20, hierloc.keyframes):
    # a frame becomes a keyframe when it moved this far (map units) or turned this much (degrees) from the
    # last keyframe, or when the last keyframe is older than keyframe_max_gap_s (0: no time rule).
    keyframe_min_translation: float = _num(0.1, 0.0, 1e6)
    keyframe_min_rotation_deg: float = _num(5.0, 0.0, 180.0)
    keyframe_max_gap_s: float = _num(0.0, 0.0, 1e6)

    def validate(self) -> None:
        _check(self.resize_max is None or self.resize_max >= 64, "resize_max must be >= 64 or null")
        _check(len(self.descriptor_scales) <= 4, f"descriptor_scales: at most 4, got {len(self.descriptor_scales)}")
        _check(
            all(s < 1.0 for s in self.descriptor_scales) and len(set(self.descriptor_scales)) == len(self.descriptor_scales),
            f"descriptor_scales must be distinct factors below 1 (1 is the map's own scale), got {self.descriptor_scales}",
        )
        _check(self.num_pairs > 0, "num_pairs must be > 0")
        _check(0 < self.max_view_angle_deg <= 180, "max_view_angle_deg must be in (0, 180]")
        _check(0 < self.ratio <= 1, "ratio must be in (0, 1]")
        _check(self.epipolar_px > 0, "epipolar_px must be > 0")
        _check(self.max_reprojection_px > 0, "max_reprojection_px must be > 0")
        _check(self.min_triangulation_angle_deg >= 0, "min_triangulation_angle_deg must be >= 0")
        _check(self.refine_iterations >= 0, "refine_iterations must be >= 0")


@dataclass
class Profile:
    name: str = "default"
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    governor: GovernorConfig = field(default_factory=GovernorConfig)
    stream: StreamConfig = field(default_factory=StreamConfig)
    profiler: ProfilerConfig = field(default_factory=ProfilerConfig)
    build: BuildConfig = field(default_factory=BuildConfig)
    # The device's cost model, given in memory (tests, benchmarks); from files it is a device file of
    # its own, named by governor.device (load_device), never a profile section.
    device: DeviceConfig | None = None

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(value):
                try:
                    _check_ranges(value)
                    _check_choices(value)
                    value.validate()
                except ProfileError as error:
                    raise ProfileError(f"{f.name}.{error}") from None
        for rule in PROFILE_RULES:
            _check(rule.holds(self), rule.message)

    def replace(self, **sections: dict) -> "Profile":
        """A copy with some keys overridden, e.g. ``profile.replace(matching={"epsilon": 0})``."""
        merged = to_dict(self)
        for section, values in sections.items():
            if isinstance(values, dict) and isinstance(merged.get(section), dict):
                merged[section].update(values)
            else:
                merged[section] = values
        return from_dict(merged, "<override>")


@dataclass(frozen=True)
class ProfileRule:
    """A rule between sections, checked by :meth:`Profile.validate` (named, so each is written once)."""

    name: str
    holds: typing.Callable[[Profile], bool]
    message: str


PROFILE_RULES = (
    ProfileRule(
        "descriptor scales are XFeat's",
        lambda p: not (p.build.descriptor_scales and p.features.kind != "xfeat"),
        "build.descriptor_scales applies to features.kind xfeat only (SIFT's scale space is scale-invariant already)",
    ),
    ProfileRule(
        "the direct rung matches medoids",
        lambda p: (
            not ((p.localizer.fallback == "direct" or p.localizer.direct_max_points > 0) and p.matching.descriptors == "observations")
        ),
        "localizer.fallback: direct and direct_max_points match the points' medoid descriptors: "
        "use matching.descriptors: medoid (observations would match every keyframe's observations)",
    ),
    ProfileRule(
        "XFeat tracks at its graph's size",
        lambda p: p.features.kind != "xfeat" or p.stream.resize_max == 0 or p.stream.resize_max >= p.features.resize_max,
        "stream.resize_max: XFeat runs fixed-size graphs (models/xfeat_WxH.onnx): with features.kind: xfeat keep "
        "stream.resize_max at 0 (fewer keypoints, stream.max_keypoints, are fine)",
    ),
)


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ProfileError(message)


def _check_ranges(section) -> None:
    """Every numeric field is finite and inside its declared range (``_num``)."""
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        if "range" not in f.metadata:
            continue
        low, high = f.metadata["range"]
        above, below = f.metadata.get("open", (False, False))
        interval = f"{'(' if above else '['}{low}, {high}{')' if below else ']'}"
        for item in value if isinstance(value, list) else [value]:  # a list's range holds for each item
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                continue
            _check(math.isfinite(item), f"{f.name} must be finite, got {_short(item)}")
            inside = (low < item if above else low <= item) and (item < high if below else item <= high)
            _check(inside, f"{f.name} must be in {interval}, got {_short(item)}")


def _check_choices(section) -> None:
    """Every ``Literal`` field (or list of them) holds one of its choices (a section made in code
    is not coerced from YAML, so this runs at validation too)."""
    hints = typing.get_type_hints(type(section))
    for f in dataclasses.fields(section):
        annotation = hints[f.name]
        value = getattr(section, f.name)
        if typing.get_origin(annotation) is list:
            (annotation,) = typing.get_args(annotation)
            values = value
        else:
            values = [value]
        if typing.get_origin(annotation) is Literal:
            for item in values:
                _check(item in typing.get_args(annotation), _choice_message(f.name, item, annotation))


def _choice_message(name: str, value, annotation) -> str:
    return f"{name} must be one of {', '.join(map(str, typing.get_args(annotation)))}, got {_short(value)}"


def to_dict(profile: Profile) -> dict:
    return dataclasses.asdict(profile)


def _coerce(value, annotation, where: str):
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ProfileError(f"{where}: expected a mapping, got {type(value).__name__}")
        return _build(annotation, value, where)
    if origin is list:
        (item,) = typing.get_args(annotation)
        if not isinstance(value, list):
            raise ProfileError(f"{where}: expected a list, got {type(value).__name__}")
        return [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], where)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ProfileError(f"{where}: expected true or false, got {_short(value)}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProfileError(f"{where}: expected an integer, got {_short(value)}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProfileError(f"{where}: expected a number, got {_short(value)}")
        if isinstance(value, int) and abs(value) > 1e300:
            raise ProfileError(f"{where}: number out of range, got {_short(value)}")
        if not math.isfinite(value):
            raise ProfileError(f"{where}: expected a finite number, got {_short(value)}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ProfileError(f"{where}: expected a string, got {_short(value)}")
        return value
    if origin is Literal:
        if not isinstance(value, str) or value not in typing.get_args(annotation):
            raise ProfileError(f"{where}: must be one of {', '.join(map(str, typing.get_args(annotation)))}, got {_short(value)}")
        return value
    return value


def _build(cls, data: dict, where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in names]
    if unknown:
        shown = ", ".join(_short(k, 40) for k in unknown[:5]) + (f" and {len(unknown) - 5} more" if len(unknown) > 5 else "")
        raise ProfileError(f"{where or 'top level'}: unknown key(s) {shown}; known: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)


def from_dict(data: dict, source: str = "<dict>") -> Profile:
    try:
        if not isinstance(data, dict):
            raise ProfileError(f"a profile must be a mapping of sections, got {type(data).__name__}")
        data = {k: v for k, v in data.items() if k != "base"}
        if data.get("device") is not None and source.endswith((".yaml", ".yml")):
            raise ProfileError(
                "device: a device cost model is a file of its own (devices/NAME.yaml, as hierloc calibrate "
                "writes it), not a profile section: move the section's contents into such a file and set "
                "governor.device: PATH (or pass --device PATH)"
            )
        profile = _build(Profile, data, "")
        profile.validate()
    except ProfileError as error:
        raise ProfileError(_cap(f"{source}: {error}")) from None
    return profile


def _read_yaml(path: Path) -> dict:
    try:
        with open(path, "rb") as handle:
            raw = handle.read(MAX_PROFILE_BYTES + 1)
    except FileNotFoundError:
        raise ProfileError(f"{path}: profile file not found") from None
    except IsADirectoryError:
        raise ProfileError(f"{path}: is a directory, not a profile file") from None
    except OSError as error:
        raise ProfileError(f"{path}: cannot read ({error.strerror or type(error).__name__})") from None
    if len(raw) > MAX_PROFILE_BYTES:
        raise ProfileError(f"{path}: larger than {MAX_PROFILE_BYTES} bytes: not a profile")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ProfileError(f"{path}: not UTF-8 text (byte {error.start})") from None
    try:
        data = load_yaml(text)
    except YamlRefused as error:
        raise ProfileError(_cap(f"{path}: not valid YAML ({error})")) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: a profile must be a mapping of sections, got {type(data).__name__}")
    return data


def _shipped_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("hierloc.profiles").iterdir() if p.name.endswith(".yaml"))


def profile_path(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> Path:
    """A shipped profile by name (``default``, ``fast``, ...) or a path to a ``.yaml`` file.

    ``relative_to``: the folder a ``base:`` path is read from (the profile naming it)."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")):
        path = Path(text).expanduser()
        return path if path.is_absolute() or relative_to is None else relative_to / path
    if os.sep in text or "/" in text or text.startswith("."):
        raise ProfileError(f"profile {_short(text)}: name a shipped profile ({', '.join(_shipped_names())}) or a .yaml file")
    shipped = resources.files("hierloc.profiles") / f"{text}.yaml"
    if not shipped.is_file():
        raise ProfileError(f"no shipped profile named {_short(text)}; available: {_shipped_names()}")
    return Path(str(shipped))


def load_profile(name_or_path: str | os.PathLike = "default") -> Profile:
    return _load(profile_path(name_or_path), [])


def _shipped_devices() -> list[str]:
    folder = resources.files("hierloc.profiles") / "devices"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml")) if folder.is_dir() else []


def device_path(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> Path:
    """A shipped device cost model by name (``x86-2core``: ``profiles/devices/NAME.yaml``) or a ``.yaml`` path."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")):
        path = Path(text).expanduser()
        return path if path.is_absolute() or relative_to is None else relative_to / path
    shipped = resources.files("hierloc.profiles") / "devices" / f"{text}.yaml"
    if os.sep in text or "/" in text or text.startswith(".") or not shipped.is_file():
        raise ProfileError(f"device {_short(text)}: name a shipped device ({', '.join(_shipped_devices())}) or a .yaml file")
    return Path(str(shipped))


def load_device(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> DeviceConfig:
    """A device cost model file (what ``hierloc calibrate`` writes): the :class:`DeviceConfig`
    fields at the top level, validated; a profile given instead is refused by name."""
    path = device_path(name_or_path, relative_to)
    data = _read_yaml(path)
    device_keys = {f.name for f in dataclasses.fields(DeviceConfig)}  # name and matching are both
    sections = sorted(set(data) & ({f.name for f in dataclasses.fields(Profile)} | {"base"}) - device_keys)
    if sections:
        raise ProfileError(f"{path}: a profile (sections {', '.join(sections)}), not a device cost model (hierloc calibrate writes those)")
    try:
        device = _build(DeviceConfig, data, "")
        _check_ranges(device)
        device.validate()
    except ProfileError as error:
        raise ProfileError(_cap(f"{path}: {error}")) from None
    return device


def _load(path: Path, chain: list[Path]) -> Profile:
    try:
        key = path.resolve()
    except (OSError, RuntimeError):
        key = path
    if key in chain:
        cycle = " -> ".join(str(p) for p in [*chain, key])
        raise ProfileError(_cap(f"{path}: base profiles form a cycle ({cycle})"))
    if len(chain) >= MAX_BASE_DEPTH:
        raise ProfileError(f"{path}: base profiles nest deeper than {MAX_BASE_DEPTH}")
    data = _read_yaml(path)
    merged: dict = {}
    base = data.get("base")
    if base is not None:
        if not isinstance(base, str) or not base:
            raise ProfileError(f"{path}: base must name a shipped profile or a .yaml file, got {_short(base)}")
        try:
            base_path = profile_path(base, relative_to=path.parent)
        except ProfileError as error:
            raise ProfileError(_cap(f"{path}: base: {error}")) from None
        merged = to_dict(_load(base_path, [*chain, key]))
    for name, value in data.items():
        if isinstance(value, dict) and isinstance(merged.get(name), dict):
            merged[name] = {**merged[name], **value}
        else:
            merged[name] = value
    try:
        return from_dict(merged, str(path))
    except ProfileError as error:
        message = str(error)
        raise ProfileError(_cap(message if message.startswith(str(path)) else f"{path}: {message}")) from None
