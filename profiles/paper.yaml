# hierloc before issue 8, the paper's pipeline: one SIFT descriptor per 3D point (the medoid),
# one-sided ratio test, P3P RANSAC at 4 px to its 10,000-iteration cap, the first valid place
# ends the search. Kept to reproduce the paper's numbers and as `hierloc-bench compare`'s "before".
base: default
name: paper
features:
  root_sift: false
  rich_inliers: 0  # every frame at the full keypoint budget, as the paper (the default's per-frame cap, issue 31)
retrieval:
  rerank: none  # the network's order, as the paper (the geometric re-ranking is the default's, issue 32)
  cascade: none  # the network on every frame, as the paper
  thumbnail_fusion: fixed  # the network alone, as the paper (the default weighs the thumbnail in per query, issue 32)
  thumbnail_weight: 0.0
matching:
  descriptors: medoid
  rule: ratio
  exact_points_per_check: 100  # the ratio test's measured crossover (the mutual check's is higher: default.yaml)
  index_words: 0  # no matching vocabulary (issue 31): exact search and FLANN, as the paper's epsilon means
pose:
  solver: p3p
  reprojection_error_px: 4.0
  iterations: 10000
  refine_anneal_px: 0.0
  max_time_ms: 0.0
  round_iterations: 250
localizer:
  place_loop: first
  places: paper  # the connected components of the N prior frames (issue 18's grown places are the default's)
  accept_min_inliers: 12
  accept_min_inlier_ratio: 0.0
