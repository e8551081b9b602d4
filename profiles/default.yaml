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
  root_sift: true  # the map records it (docs/DECISIONS.md: features.root_sift)
retrieval:
  model: default
  providers: [tensorrt, cuda, cpu]
  threads: 1  # one core for the network, one for SIFT beside it (localizer.concurrent; hierloc-bench concurrency)
  num_prior_frames: 10
  pca_dim: 512  # capped by the keyframe count and the model's descriptor dim (256 for the default)
  exhaustive_max_keyframes: 20000  # exact search up to here; two-stage (coarse_dim, shortlist) above
  coarse_dim: 64
  shortlist: 1000
matching:
  epsilon: 3.0
  ratio: 0.8
  descriptors: medoid
  rule: mutual
  exact_points_per_check: 250  # exact search up to 250 x FLANN checks points (16,000 at epsilon 3)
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
  place_min_shared: 3
  place_min_new_points: 0.3
  prior_candidates: 0
governor:
  enabled: false
  frame_budget_ms: 451.0
  recover_fraction: 0.8  # climb back to a richer (N, epsilon) only when predicted under 80 % of the budget
