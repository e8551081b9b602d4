# The default profile: the paper's retrieval and places (N = 10 prior frames, epsilon = 3), 640 px
# queries, with issue 8's matching and pose (measured against the hloc-style reference; the
# paper's pipeline is the `paper` profile). The dataclass defaults (hierloc.config.Profile()) are
# this file, so a profile without `base:` runs what this one does (a test keeps them equal).
name: default
features:
  max_keypoints: 2000
  resize_max: 640
  max_image_pixels: 16777216  # 16 MP: larger images are refused from their header, before decoding
  root_sift: true  # option 2, alone on the paper's pipeline: templering R@5mm 0.83 -> 0.92; the map records it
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
  descriptors: medoid  # option 1: per-observation matching cost 2-5x the matching time for no recall here
  rule: mutual  # option 5, alone: templering R@2/5/10mm 0.71/0.83/0.96 -> 0.75/0.92/1.0
  # exact BLAS search while the place has <= 250 x FLANN checks points (16,000 at epsilon 3): with the mutual check
  # the approximate path (trees built per frame + the reverse check) was slower than exact up to ~10k points on real
  # RootSIFT (5k: 170 vs 114 ms; 20k: 365 vs 470 ms, 4 trees, README "Matching and epsilon"); the ratio test's crossover is 100
  exact_points_per_check: 250
pose:
  solver: usac  # option 3: PROSAC-ordered USAC in rounds, capped (see hierloc.pose)
  reprojection_error_px: 12.0  # hloc's; wins on templering with the annealed refinement below
  refine_anneal_px: 0.75  # LM refits within 6, 3, 1.5, 0.75 px: templering R@2/5mm 0.79/0.92 (to 1.5 px), 0.92/0.96 (to 0.75)
  round_iterations: 1000  # clock read every 1,000 iterations (~5 ms here): PnP p95 39 vs 67 ms at 250 (load 13)
  max_time_ms: 20.0  # time cap of the PnP rounds (a hopeless place); a round on 300 matches is ~1.3 ms here
  min_inliers: 12
localizer:
  prior: retrieval
  place_loop: pooled  # option 4: one PnP over all places' matches; the acceptance test: accept_min_*
  concurrent: true  # the network in a thread beside SIFT
  # Issue 18: places grown through the covisibility graph (the paper's policy: places: paper).
  # tum_rpy (358 keyframes, 2,327 points, 120 queries), Recall @ 10 cm, paper -> grown (80 keyframes):
  # MNV+SIFT 94.2 -> 95.8 %, Perfect+SIFT 90.8 -> 95.8 %, Direct+SIFT 97.5 %; points matched p50
  # 197 -> 2,057. At 40 keyframes: 95.0 / 95.0 % at 1,469 points.
  places: grown
  place_points: 4000  # kitti07 (7,647 points): 100 % at 4,000 as at the paper's ~1,400 and at the whole map
  place_max_keyframes: 80
  place_min_shared: 3  # tum_rpy's blurred keyframes hold 2-8 points: k = 20 never grows from them
  place_min_new_points: 0.3  # near-duplicates skipped: Perfect+SIFT 93.3 -> 95.0 % (k = 3, 40 keyframes)
  prior_candidates: 0  # diverse prior frames (30 candidates, prior_min_new_points 0.3): MNV 95.8, Perfect 94.2 %: no gain
governor:
  enabled: false
  frame_budget_ms: 451.0
  recover_fraction: 0.8  # climb back to a richer (N, epsilon) only when predicted under 80 % of the budget
# Issue 19, a camera stream (hierloc.tracking): track from the last confirmed pose (no network),
# the hierarchy after a failure, a low-inlier frame and every retrieval_every frames; a pose is
# published consistent only when it agrees with the motion model or confirms a relocalization.
stream:
  enabled: true  # serve: cameras and played sequences (the drop folder: serve --stream)
  retrieval_every: 10
  search_radius_px: 24.0  # guided matching window at the working resolution
  ratio_neighbourhood: true  # the guided ratio test against the window's 3 x 3 cells: tum_rpy R@5cm 96.7 -> 97.5 % (min_inliers 100)
  # tum_rpy's 120 queries in order, R@5cm of the stream (per-frame: 100 %): min_inliers 30 and a second pass below
  # 100 inliers 93.3 %; 100 without a second pass 97.5 %; 60 / 300: 98.3 %; 100 / 300: 99.2 %
  min_inliers: 100  # guided poses with fewer inliers were the inaccurate ones (0.37 m off with 36, where per-frame had 690)
  refine_below_inliers: 300  # a second guided pass from the pose found below this many inliers
  confirm: 3
  max_inconsistent: 3
  max_speed: 20.0  # m/s: a car; tum_rpy's hand-held camera moves < 0.2 m/s, kitti07 < 8.5 m/s
  max_angular_speed: 180.0  # deg/s off the constant-rate rotation: tum_rpy's hand-held turns reach 127 deg/s off it at 5 Hz
  max_deviation_m: 0.15  # + max_acceleration dt^2/2 off the constant-velocity position: kitti07 0.12 m at 5 Hz, tum_rpy 0.04
  max_acceleration: 5.0
