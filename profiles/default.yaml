# The default profile: the paper's settings (N = 10 prior frames, epsilon = 3), 640 px queries.
name: default
features:
  max_keypoints: 2000
  resize_max: 640
retrieval:
  model: default
  providers: [tensorrt, cuda, cpu]
  threads: 2
  num_prior_frames: 10
  pca_dim: 512
matching:
  epsilon: 3.0
  ratio: 0.8
pose:
  solver: p3p
  reprojection_error_px: 8.0
  min_inliers: 12
localizer:
  prior: retrieval
  stop_at_first_valid: true
governor:
  enabled: false
  frame_budget_ms: 451.0
