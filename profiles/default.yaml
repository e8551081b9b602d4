# The default profile: the paper's retrieval (N = 10 prior frames, epsilon = 3), 640 px queries,
# with the matching, pose and places measured best against the hloc-style reference (the paper's
# pipeline is the `paper` profile). The dataclass defaults (hierloc.config.Profile()) are this
# file, so a profile without `base:` runs what this one does (a test keeps them equal). Why each
# value: docs/DECISIONS.md, by field.
name: default
features:
  max_keypoints: 2000
  resize_max: 640
  max_image_pixels: 16777216  # 16 MP: larger images are refused from their header, before decoding
  # a frame on its own extracts at most rich_max_keypoints after a pose with rich_inliers inliers (0: off; not under a
  # governor or a forced setting; a stream's frames: stream.rich_*): the corridor per frame 1.74-1.82 -> 1.65-1.66x (docs/DECISIONS.md)
  rich_inliers: 500
  rich_max_keypoints: 1500
  root_sift: true  # the map records it (docs/DECISIONS.md: features.root_sift)
  # SIFT's contrast threshold of a frame localized on its own (per frame); a map's features are build.contrast_threshold's,
  # a stream's frames stream.contrast_threshold's. 0.03 here: tum_rpy per frame 1.94 -> 1.73x a plain SIFT, but in
  # hierloc-bench results MNV+SIFT R@5cm tum_rpy 99.2 -> 96.7 %, tum_rpy_split 89.1 -> 86.6 % (docs/DECISIONS.md)
  contrast_threshold: 0.02
retrieval:
  model: default
  providers: [tensorrt, cuda, cpu]
  threads: 1  # one core for the network, one for SIFT beside it (localizer.concurrent; hierloc-bench concurrency)
  num_prior_frames: 10
  pca_dim: 512  # capped by the keyframe count and the model's descriptor dim (256 for the default)
  whitening: 1.0  # PCA whitening fitted on the map's keyframes (0: plain PCA); tum_rpy_split place recall@10 0.60 -> 0.79 (issue 32)
  whitening_shrinkage: 0.001  # x the largest variance, added to each before dividing
  fusion: none  # votes: the frame's own RootSIFT votes fused with the network's ranking (hierloc.localize.votes); no gain on tum_rpy_split (issue 32)
  fusion_weight: 0.5  # the votes' share in the reciprocal rank fusion
  fusion_candidates: 50  # the network's candidates fused, and the voted keyframes kept
  rerank: pose  # the network's rerank_candidates ordered by a P3P pose from the frame's keypoints (hierloc.localize.votes); tum_rpy_split place recall@10 0.79 -> 0.93 with localizer.prior_min_new_points (issue 32)
  rerank_candidates: 50
  rerank_iterations: 300  # RANSAC iterations of that pose
  cascade: thumbnail  # the thumbnail's rerank_candidates re-ranked first; the network only where they verify no pose (DECISIONS.md, issue 31)
  cascade_min_inliers: 250  # the first pass's RANSAC inliers at which its pose is the frame's
  cascade_prior_min_inliers: 80  # ... and at which its candidates stand for the network's as the prior frames (the place search runs on them; issue 31)
  cascade_min_share: 0.34  # under this share of recent frames standing, the network beside the features again (a first pass that fails costs ~10 %)
  thumbnail_weight: 0.0  # the 32x24 thumbnail's share of the similarity (the map stores it); 0.7 (profile seasons): Nordland R@5 15 -> 56 %, tum_rpy_split place recall 0.93 -> 0.86 (issue 32)
  thumbnail_fusion: adaptive  # the network and the thumbnail weighed per query (hierloc.localize.thumbnail): Nordland held-out R@5 15.1 -> 54.5 % (thumbnail 51.2), tum_rpy_split prior place recall 0.93, MNV+SIFT within 1 point of Perfect+SIFT on tum_rpy, tum_rpy_split, kitti07 (issue 32)
  thumbnail_adaptive_power: 8.0  # 4 was best on Nordland's first half but cost tum_rpy_split 2 queries at 5 cm; 8 keeps them (docs/DECISIONS.md)
  exhaustive_max_keyframes: 20000  # exact search up to here; two-stage (coarse_dim, shortlist) above
  coarse_dim: 64
  shortlist: 1000
matching:
  epsilon: 3.0
  ratio: 0.8
  descriptors: medoid
  rule: mutual
  exact_points_per_check: 250  # exact search up to 250 x FLANN checks points (16,000 at epsilon 3)
  index_words: 8  # places of index_min_points or more through the map's vocabulary (issue 31), 8 nearest words a keypoint
  index_min_points: 1000
pose:
  solver: usac
  reprojection_error_px: 12.0
  refine_anneal_px: 0.75
  round_iterations: 1000
  max_time_ms: 20.0
  min_inliers: 12
localizer:
  prior: retrieval
  place_loop: pooled
  concurrent: true  # the network in a thread beside SIFT
  places: grown  # the paper's policy: places: paper
  place_points: 4000
  place_max_keyframes: 80
  place_check_points: 0  # places reordered by a cheap match count before the search; no gain under pooled (DECISIONS.md)
  place_min_shared: 3
  place_min_new_points: 0.3
  prior_candidates: 50  # the N prior frames chosen from the (re-ranked) 50 best, each adding new points (issue 32)
  prior_min_new_points: 0.5
  rerank_pose_min_inliers: 200  # the re-rank's verified pose, refined on its matches, is the frame's with this many inliers (0: off; DECISIONS.md)
  rerank_fallback: true  # a frame on its own whose places by that pose gave none searches those of the order the re-rank was given
  rerank_fallback_below_inliers: 100  # ... or gave a pose under 100 inliers: the pose with more inliers stands
governor:
  enabled: false
  frame_budget_ms: 451.0
  recover_fraction: 0.8  # climb back to a richer (N, epsilon) only when predicted under 80 % of the budget
# Issue 19, a camera stream (hierloc.stream.tracking): track from the last confirmed pose (no network),
# the hierarchy after a failure, a low-inlier frame and every retrieval_every frames; a pose is
# published consistent only when it agrees with the motion model or confirms a relocalization.
stream:
  enabled: true  # serve: cameras and played sequences (the drop folder: serve --stream)
  retrieval_every: 10
  background_check: true  # the periodic check runs beside the tracked frame, its verdict the next ready frame's (issue 31)
  # the check agrees when it retrieved a tracked keyframe or one sharing 20 % of its points with them (the place): by
  # frames alone the corridor's checks disagreed 7 times of 12 while tracking was right (stream p95 2.4 -> 1.4x a SIFT)
  check_min_shared: 0.2
  check_first: thumbnail  # the check's first pass: keyframe thumbnails, the network only where they disagree (kitti07 budget 92-93 -> 100 % inside; DECISIONS.md)
  # under a budget the network does not fit, a relocalization uses the last check's frames (if at most this many
  # frames old) and the keyframes around the last pose (this many times covisible/nearest_frames); the network in the background
  background_prior_frames: 10
  background_widen: 2
  search_radius_px: 24.0  # guided matching window at the working resolution
  # the tracking rung (issue 31, docs/LATENCY.md): tracked frames extract at 480 px (0: features.resize_max), a
  # failed one extracts again at the full size to relocalize. Stream p50 over a plain SIFT 1.66 -> 1.13x (tum_rpy),
  # 1.42 -> 1.01x (kitti07), R@5cm within one query of 120; keypoints cost little (SIFT follows its pixels)
  max_keypoints: 1500  # tracked frames' keypoint budget (0: features.max_keypoints): the corridor's frames filled 2,000, stream p50 1.53 -> 1.43x a plain SIFT (1,000: 1.23x, but tum_rpy_split's tracked stream R@5cm 90.8 -> 88.2 %); tum_rpy, kitti07 unchanged (docs/DECISIONS.md)
  # ... 1,000 after a consistent pose with 500 inliers or more: the corridor's stream p50 1.46-1.49 -> 1.25-1.27x a
  # plain SIFT, every recall cell of hierloc-bench results kept (at 300: tum_rpy's tracked stream lost one query)
  rich_inliers: 500
  rich_max_keypoints: 1000
  resize_max: 480
  contrast_threshold: 0.02  # a stream's frames' SIFT, tracked or not (0: features'): 0.03 cost tum_rpy_split's stream R@5cm 89.9 -> 87.4 %
  cascade: true  # retrieval.cascade for relocalizations too: the network on fewer of them (tum_rpy_split 17 -> 10 of 119), recall the same (DECISIONS.md)
  cascade_prior_min_inliers: 40  # ... its candidates standing from 40 verified inliers (0: the retrieval's 80): tum_rpy_split's network frames 10 -> 1
  # a tracked frame by optical flow instead of SIFT (hierloc.stream.flow): "flow" lost R@5cm on tum_rpy (98.3 -> 92.5 %,
  # docs/LATENCY.md), so the free stream extracts; a governor's calibrated flow rung (device tracking_rungs) may still run it
  tracking: features
  ratio_neighbourhood: true  # the guided ratio test against the window's 3 x 3 cells: tum_rpy R@5cm 96.7 -> 97.5 % (min_inliers 100)
  # tum_rpy's 120 queries in order, R@5cm of the stream (per-frame: 100 %): min_inliers 30 and a second pass below
  # 100 inliers 93.3 %; 100 without a second pass 97.5 %; 60 / 300: 98.3 %; 100 / 300: 99.2 %
  min_inliers: 100  # guided poses with fewer inliers were the inaccurate ones (0.37 m off with 36, where per-frame had 690)
  budget_min_inliers: 50  # under a budget with no place search left, a guided pose of 50-99 inliers stands: tum_rpy budget 50 % of p50, 89.2 -> 90.8-92.5 % of frames inside, R@5cm 94.2 % either way (docs/LATENCY.md)
  # a relocalization (the hierarchy ran on the frame) under min_inliers with at least this many inliers is tracked
  # from: on the next frame the hierarchy finds what it found. tum_rpy_split's stream: network frames 25 -> 16, R@5cm
  # 90.8 -> 91.6 %; tum_rpy 10 -> 8 (R@1cm one query less); kitti07, the corridor unchanged (100: as before; docs/DECISIONS.md)
  relocalized_min_inliers: 30
  # ... and a relocalization near a pose (after a consistent weak frame, or a chain's next pose) extracts at the
  # tracking rung below (480 px, 1,500 keypoints), not at the full setting (after a failure with no chain, with no
  # pose at all, under a governor: the full setting). tum_rpy_split's stream p95 over a plain SIFT 2.22 / 2.24 ->
  # 1.83 / 1.69x, R@1 / 5 / 10 cm 16.0 / 89.1 / 98.3 -> 16.8 / 90.8 / 100 %; tum_rpy R@5cm 99.2 -> 98.3 % (one
  # query of 120); a stream's first chain: kitti07 and tum_rpy_split as before, tum_rpy confirmed a frame earlier
  relocalize_at_rung: true
  refine_below_inliers: 300  # a second guided pass from the pose found below this many inliers
  # that second pass made cheap (issue 31, docs/LATENCY.md): a PnP that refines the first pass's pose instead of RANSAC
  # (RANSAC when it fails); its window stays the frame's: 0.75 saved 0.7 ms a tracked 240 px frame but cost the
  # budgeted stream's R@5cm a frame of 120 in some runs (0.958 -> 0.950, twice 0.942), 0.5 two frames in every run
  refine_radius_scale: 1.0
  refine_seeded: true
  confirm: 3
  max_inconsistent: 3
  max_speed: 20.0  # m/s: a car; tum_rpy's hand-held camera moves < 0.2 m/s, kitti07 < 8.5 m/s
  max_angular_speed: 180.0  # deg/s off the constant-rate rotation: tum_rpy's hand-held turns reach 127 deg/s off it at 5 Hz
  max_deviation_m: 0.15  # + max_acceleration dt^2/2 off the constant-velocity position: kitti07 0.12 m at 5 Hz, tum_rpy 0.04
  max_acceleration: 5.0
build:
  contrast_threshold: 0.02  # map features (null: features.contrast_threshold): a map keeps its keypoints when the queries' threshold changes
