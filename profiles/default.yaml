# The default profile: the paper's settings (N = 10 prior frames, epsilon = 3), 640 px queries.
name: default
features:
  max_keypoints: 2000
  resize_max: 640
  max_image_pixels: 16777216  # 16 MP: larger images are refused from their header, before decoding
retrieval:
  model: default
  providers: [tensorrt, cuda, cpu]
  threads: 2
  num_prior_frames: 10
  pca_dim: 512  # capped by the keyframe count and the model's descriptor dim (256 for the default)
  exhaustive_max_keyframes: 20000  # exact search up to here; two-stage (coarse_dim, shortlist) above
  coarse_dim: 64
  shortlist: 1000
matching:
  epsilon: 3.0
  ratio: 0.8
  exact_points_per_check: 100  # exact BLAS search while the place has <= 100 x FLANN checks points (faster, measured)
pose:
  solver: p3p
  reprojection_error_px: 4.0
  min_inliers: 12
localizer:
  prior: retrieval
  stop_at_first_valid: true
governor:
  enabled: false
  frame_budget_ms: 451.0
  recover_fraction: 0.8  # climb back to a richer (N, epsilon) only when predicted under 80 % of the budget
