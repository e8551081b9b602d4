"""The profile's sections (``profiles/*.yaml``), one dataclass each, the rules between sections, and
the profile as a mapping and back."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Literal

from .device import DeviceConfig
from .fields import ProfileError, _build, _cap, _check, _check_choices, _check_ranges, _num

FeatureKind = Literal["sift", "xfeat"]
PriorSource = Literal["retrieval", "oracle", "all"]
PlacePolicy = Literal["paper", "grown"]  # localizer.places: hierloc.localize.clustering.make_clusterer
PLACE_POLICIES = typing.get_args(PlacePolicy)


@dataclass
class FeaturesConfig:
    kind: FeatureKind = "sift"  # sift (OpenCV) | xfeat (ONNX, runs on the accelerator when there is one)
    max_keypoints: int = _num(2000, 1, 100_000)
    resize_max: int = _num(640, 64, 16384)  # longer image side the query is resized to (intrinsics follow)
    # refuse images above this many pixels before decoding (a 30000x30000 PNG needs 2 GB); 16 MP
    # leaves a Jetson's shared memory for the rest while taking any camera a robot carries
    max_image_pixels: int = _num(1 << 24, 1, 1 << 30)
    # a frame on its own (per frame, no governor, no forced setting) extracts at most rich_max_keypoints after
    # one whose pose had rich_inliers inliers or more (0: off; a stream's frames follow stream.rich_*): the
    # synthetic corridor's frames filled the 2,000 with ~700 inliers, per frame 1.74-1.82 -> 1.65-1.66x a plain SIFT
    # (docs/DECISIONS.md); a cap on every frame lost tum_rpy_split two queries at 5 cm
    rich_inliers: int = _num(500, 0, 1_000_000)
    rich_max_keypoints: int = _num(1500, 0, 1_000_000)
    # sift only
    # a frame localized on its own (per frame); a map's features are build.contrast_threshold's, a
    # stream's frames (tracked and relocalized) stream.contrast_threshold's (docs/DECISIONS.md)
    contrast_threshold: float = _num(0.02, 1e-6, 1.0)
    edge_threshold: float = _num(10.0, 1.0, 1000.0)
    root_sift: bool = True  # RootSIFT (issue 8, option 2: templering R@5mm 0.83 -> 0.92); the map records it
    threads: int = _num(0, 0, 1024)  # cv2.setNumThreads for SIFT; 0: every usable core beside the network, else OpenCV's default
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
    # A second prior from the frame's own local features (hierloc.localize.votes, issue 32): "votes" fuses the
    # network's fusion_candidates best with the keyframes the keypoints vote for through the map's
    # vocabulary (reciprocal rank fusion, fusion_weight the votes' share); "none": the network alone.
    fusion: Literal["none", "votes"] = "none"
    fusion_weight: float = _num(0.5, 0.0, 1.0)
    fusion_candidates: int = _num(50, 1, 100_000)
    # Geometric re-ranking of the network's rerank_candidates best once the frame's features exist
    # (hierloc.localize.votes.GeometricRerank, issue 32): "pose": the keypoints matched through the map's
    # vocabulary to the candidates' points, one P3P RANSAC (rerank_iterations, pose.reprojection_error_px)
    # and the candidates ordered by that pose as the oracle orders keyframes; "inliers": one RANSAC a
    # candidate, ordered by its inliers; "none": the network's order. After the fusion when both are on.
    rerank: Literal["none", "pose", "inliers"] = "pose"
    rerank_candidates: int = _num(50, 1, 100_000)
    rerank_iterations: int = _num(300, 1, 1_000_000)
    # A first pass that needs no network (hierloc.localize.priors.ThumbnailFirst, issue 31 item 3): "thumbnail":
    # the frame's thumbnail's rerank_candidates nearest keyframes re-ranked with its features first; a pose verified
    # there with cascade_prior_min_inliers RANSAC inliers stands (its prior frames, and its pose at
    # cascade_min_inliers; the network does not run); otherwise the network runs then, alone on the cores. "none":
    # the network beside the local features on every frame. While the first pass stands on fewer than
    # cascade_min_share of the last 16 frames that tried it (or were judged by the network's verified pose instead),
    # the network runs beside the features again (one frame in 8 tries the first pass; 0: every frame tries it).
    cascade: Literal["none", "thumbnail"] = "thumbnail"
    cascade_min_inliers: int = _num(250, 1, 1_000_000)
    # The first pass's verified RANSAC inliers at which its re-ranked candidates stand for the network's as the
    # prior frames (the place search then runs on them, no network); its pose is the frame's only at
    # cascade_min_inliers. The lower of the two applies (a pose that stands stands for the prior too). 80: tum_rpy_split
    # per frame 1.75-1.86x -> 1.61x a plain SIFT, the network on fewer frames (DECISIONS.md)
    cascade_prior_min_inliers: int = _num(80, 1, 1_000_000)
    cascade_min_share: float = _num(0.34, 0.0, 1.0)
    # The thumbnail's share of the global similarity (hierloc.localize.thumbnail, issue 32): (1 - w) x the
    # network's cosine + w x the 32x24 thumbnail's, both PCA'd on the map; 0: the network alone. A map
    # without the thumbnail arrays (built before them) uses the network alone whatever w.
    thumbnail_weight: float = _num(0.0, 0.0, 1.0)
    # How the thumbnail is fused: "fixed", the weight above (0: not at all); "adaptive", each query weighs
    # the two by how far each one's best score stands out of its scores over the map (query-adaptive late
    # fusion, hierloc.localize.thumbnail.AdaptiveIndex), thumbnail_weight then unused (it must be 0).
    thumbnail_fusion: Literal["fixed", "adaptive"] = "adaptive"
    # adaptive: a source's share grows as (its best z / its best z on the map's own keyframes) ** this power;
    # 0: equal shares of the standardised scores. 8 (docs/DECISIONS.md: Nordland's first half, then indoors).
    thumbnail_adaptive_power: float = _num(8.0, 0.0, 64.0)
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
        _check(
            not (self.thumbnail_fusion == "adaptive" and self.thumbnail_weight),
            f"thumbnail_weight {self.thumbnail_weight:g} is the fixed fusion's weight: with thumbnail_fusion: adaptive "
            "each query weighs the thumbnail itself; set thumbnail_weight: 0 or thumbnail_fusion: fixed",
        )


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
    # The map's vocabulary (match_words, points_word; hierloc.localize.match_index), used when epsilon > 0:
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
    # a frame whose re-rank verified a pose (retrieval.rerank: pose) takes it, refined on the re-rank's matches, when
    # it then has this many inliers: no place search (0: always the place search; DECISIONS.md)
    rerank_pose_min_inliers: int = _num(200, 0, 1_000_000)
    # a frame on its own whose places, ordered by that verified pose, gave no pose searches the places of the order the
    # re-rank was given (a wrong verified pose moves the right keyframes out; DECISIONS.md)
    rerank_fallback: bool = True
    # ... and so does one whose pose there had fewer inliers than this; the pose with more inliers stands (0: only
    # after no pose; issue 31/32, DECISIONS.md)
    rerank_fallback_below_inliers: int = _num(100, 0, 1_000_000)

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
    """Issue 19, a camera stream (:mod:`hierloc.stream.tracking`): track while it is safe, relocalize with
    the hierarchy when it is not. Speeds are metres and degrees per second of capture time."""

    enabled: bool = True  # serve tracks cameras and played sequences (the drop folder stays per-frame: serve --stream)
    retrieval_every: int = _num(10, 0, 1_000_000)  # the network runs as a background check every this many frames (0: never)
    retrieval_every_s: float = _num(0.0, 0.0, 86_400.0)  # ... or once this many seconds passed since it last ran (0: off)
    # the check on a tracked frame runs in a worker thread, its verdict taken when ready (true), or
    # the frame runs the hierarchy itself (false: the network on the frame's critical path)
    background_check: bool = True
    # a check agrees with the tracked frames when it retrieved one of them or a keyframe that shares this much of its
    # points with them (the place, as place recall counts it): by frame alone the corridor's network missed the tracked
    # keyframes in 7 of 12 checks while tracking was right, each a relocalization (stream p95 2.4x a plain SIFT)
    check_min_shared: float = _num(0.2, 0.0, 1.0, above=True)
    # the check's first pass (issue 31): the keyframe thumbnails nearest the frame's (no network); the network runs
    # only where their frames do not agree with the tracked ones. "none": the network on every check. kitti07, a
    # budget of half the free stream's p50: 92-93 % -> 100 % of frames inside after the warm-up, no check's network
    # holding a core beside the tracked frames (docs/DECISIONS.md); a map without thumbnails checks with the network
    check_first: Literal["thumbnail", "none"] = "thumbnail"
    # a relocalization under a budget the network does not fit (issue 31 item 3): prior frames that need
    # no network now, the network started in the background: the latest check's retrieved frames when it
    # ran at most this many frames ago, and the keyframes around the last pose, this many times the
    # tracked frames' covisible_frames / nearest_frames
    background_prior_frames: int = _num(10, 0, 1_000_000)
    background_widen: int = _num(2, 1, 1_000)
    covisible_frames: int = _num(10, 1, 10_000)  # keyframes seeing the most of the last pose's inliers
    nearest_frames: int = _num(5, 0, 10_000)  # + keyframes nearest to the predicted pose (position, viewing direction)
    search_radius_px: float = _num(24.0, 1.0, 10_000.0)  # guided matching window around a point's predicted pixel
    # the tracking rung (issue 31): a tracked frame's keypoint budget and working resolution, each capped
    # by the frame's own setting (0: that setting); a tracked frame that fails extracts again at the full
    # setting to relocalize. 480 px: stream p50 1.66 -> 1.13x a plain SIFT on tum_rpy (docs/LATENCY.md); 1,500
    # keypoints: the synthetic corridor's textured frames filled the 2,000 (stream p50 1.53 -> 1.43x; 1,000: 1.23x
    # but tum_rpy_split's tracked stream lost 3 queries at 5 cm, docs/DECISIONS.md)
    max_keypoints: int = _num(1500, 0, 1_000_000)
    # ... and at most rich_max_keypoints after a consistent pose with rich_inliers inliers or more (0: off):
    # a frame that follows so many needs fewer keypoints to keep min_inliers (docs/DECISIONS.md)
    rich_inliers: int = _num(500, 0, 1_000_000)
    rich_max_keypoints: int = _num(1000, 0, 1_000_000)
    resize_max: int = _num(480, 0, 100_000)
    contrast_threshold: float = _num(0.02, 0.0, 1.0)  # a stream's frames' SIFT contrast threshold, tracked or not (0: features')
    # the guided ratio test against every point of the 3 x 3 cells around the keypoint (cells of the
    # radius), not only those in its window: tum_rpy R@5cm 96.7 -> 97.5 % (120 queries, min_inliers 100, no second pass)
    ratio_neighbourhood: bool = True
    min_inliers: int = _num(100, 4, 100_000)  # fewer guided inliers: the full place search; fewer in the end: retrieval next frame
    # ... unless the frame's budget cannot afford that place search: a guided pose with at least this many
    # inliers then stands (issue 31: at a 240 px rung most frames over the budget were guided poses of
    # 70-99 inliers searched again, ending with as many); 0: never (the full search is tried)
    budget_min_inliers: int = _num(50, 0, 100_000)
    # a consistent relocalization (the hierarchy ran on the frame) with fewer inliers than min_inliers is tracked
    # from on the next frame when it has at least this many; fewer: the hierarchy again (min_inliers or more: always)
    relocalized_min_inliers: int = _num(30, 0, 100_000)
    # a relocalization near a pose extracts at the tracking rung (stream.max_keypoints / resize_max) instead of the
    # frame's full setting: after a consistent but weak frame (fewer than min_inliers: the hierarchy next), or while a
    # chain of relocalized poses awaits its confirmation; after a failure with no chain, with no pose at all, or under a
    # governor (its setting, whose cost it learns) the full setting. tum_rpy_split's stream p95 2.22-2.24 -> 1.69-1.83x
    # a plain SIFT (docs/DECISIONS.md)
    relocalize_at_rung: bool = True
    refine_below_inliers: int = _num(300, 0, 100_000)  # guided matching again with the pose found when it had fewer inliers
    # that second pass's window, this fraction of the frame's (the pose found is off by far less than the prediction)
    refine_radius_scale: float = _num(1.0, 0.0, 1.0, above=True)
    refine_seeded: bool = True  # that second pass's PnP refines the first pass's pose (no RANSAC; RANSAC when it fails)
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
    # retrieval.cascade for the stream's relocalizations too (false: the network beside their features, as without
    # the cascade). Since the first pass's candidates stand from cascade_prior_min_inliers, the network runs on
    # fewer relocalizations (tum_rpy_split 17 -> 10 of 119, tum_rpy 8 -> 3), every recall cell the same (DECISIONS.md)
    cascade: bool = True
    # ... with the first pass's candidates standing for the network's from this many verified inliers (0: the
    # retrieval's cascade_prior_min_inliers): a relocalization follows a weak frame, whose frames hold few inliers
    # (tum_rpy_split's 36-96), and the tracker checks its pose against the motion (DECISIONS.md)
    cascade_prior_min_inliers: int = _num(40, 0, 1_000_000)
    # a tracked frame without a governor's rung (issue 31, hierloc.stream.flow): "features" (SIFT at the
    # tracking rung, guided matching, PnP) or "flow" (the last inliers tracked by Lucas-Kanade optical flow
    # into the frame, PnP; a SIFT pass at the tracking rung when that fails or every flow_max_frames frames).
    # Under a budget the governor's calibrated rung says which (device tracking_rungs, kind)
    tracking: Literal["features", "flow"] = "features"
    # flow frames in a row before a SIFT pass refreshes the tracks (they only shrink): tum_rpy, stream.tracking flow,
    # R@5cm 94.2 % at 1 and 3 (36 and 49 flow frames of 120), 92.5 % at 10 and 30 (50: the set runs out first)
    flow_max_frames: int = _num(3, 1, 100_000)
    flow_window_px: int = _num(21, 3, 255)  # Lucas-Kanade window (px, per pyramid level)
    flow_levels: int = _num(3, 0, 10)  # pyramid levels above the image
    flow_max_error_px: float = _num(1.0, 0.0, 100.0, above=True)  # forward-backward: a track must come back this close

    def validate(self) -> None:
        """Each field's range or choices are its check."""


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
    # SIFT's contrast threshold for map features; None: features.contrast_threshold (the queries')
    contrast_threshold: float | None = _num(0.02, 1e-6, 1.0)
    num_pairs: int = _num(5, 1, 1000)  # nearest keyframes matched per keyframe (10: same accuracy, 2x the time)
    max_view_angle_deg: float = _num(60.0, 0.0, 180.0, above=True)  # optical axes further apart than this do not overlap
    num_wide_pairs: int = _num(5, 0, 1000)  # more partners per keyframe chosen for triangulation angle (docs/DECISIONS.md)
    wide_pair_angle_deg: float = _num(4.0, 0.0, 90.0)  # ... the angle their baseline should make at the scene depth
    min_view_overlap: float = _num(0.5, 0.0, 1.0)  # fraction of a keyframe's view the partner sees (far points)
    ratio: float = _num(0.8, 0.0, 1.0, above=True)  # Lowe's ratio (on L2 distances)
    epipolar_px: float = _num(2.0, 0.0, 100.0, above=True)  # Sampson distance to the known epipolar geometry
    max_reprojection_px: float = _num(2.0, 0.0, 100.0, above=True)  # per observation, at the working resolution
    min_triangulation_angle_deg: float = _num(1.5, 0.0, 90.0)  # the widest pair of rays of a point
    refine_iterations: int = _num(3, 0, 100)  # Gauss-Newton steps per triangulation
    max_points_per_track: int = _num(3, 0, 100)  # points per track from its best two-view samples; 0: one DLT over all
    triangulation_samples: int = _num(100, 1, 100000)  # two-view samples tried per point (all pairs below this)
    freak: bool = False  # FREAK per point (points_freak): evaluation maps of the Direct+FREAK baseline only (map build --freak)
    observation_descriptors: bool = True  # every observation's descriptor (keyframe_obs_descriptor), for matching.descriptors: observations
    match_words: int = _num(256, 0, 65536)  # the matching vocabulary's words (hierloc.localize.match_index); 0: none (exact matching)
    # XFeat only: each point also described with its keyframes shrunk by these factors (docs/DECISIONS.md)
    descriptor_scales: list[float] = field(default_factory=list, metadata={"range": (0.25, 1.0)})
    # Keyframes chosen from a stream (a bag, an image folder with a trajectory; issue 20, hierloc.build.keyframes):
    # a frame becomes a keyframe when it moved this far (map units) or turned this much (degrees) from the
    # last keyframe, or when the last keyframe is older than keyframe_max_gap_s (0: no time rule).
    keyframe_min_translation: float = _num(0.1, 0.0, 1e6)
    keyframe_min_rotation_deg: float = _num(5.0, 0.0, 180.0)
    keyframe_max_gap_s: float = _num(0.0, 0.0, 1e6)

    def validate(self) -> None:
        _check(len(self.descriptor_scales) <= 4, f"descriptor_scales: at most 4, got {len(self.descriptor_scales)}")
        _check(
            all(s < 1.0 for s in self.descriptor_scales) and len(set(self.descriptor_scales)) == len(self.descriptor_scales),
            f"descriptor_scales must be distinct factors below 1 (1 is the map's own scale), got {self.descriptor_scales}",
        )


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

    def map_features(self) -> FeaturesConfig:
        """The local features a map is built with: ``features`` at ``build.resize_max`` and
        ``build.contrast_threshold`` where they are set (every builder: a map, an update, SfM)."""
        build, features = self.build, self.features
        if build.resize_max is not None:
            features = dataclasses.replace(features, resize_max=int(build.resize_max))
        if build.contrast_threshold is not None:
            features = dataclasses.replace(features, contrast_threshold=float(build.contrast_threshold))
        return features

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


def to_dict(profile: Profile) -> dict:
    return dataclasses.asdict(profile)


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
