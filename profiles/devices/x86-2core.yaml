# Device cost model written by hierloc calibrate on tum_rpy (48 queries x 15 settings; the first 60 queries in time
# order streamed once per tracking rung, the rungs interleaved frame by frame), 2026-12-24 01:56-01:58 UTC.
# Measured on: AMD EPYC, 2 logical cores, x86_64 (no AVX-512/VNNI), 23.5 GiB, Python 3.11.7, numpy 2.4.6,
#   OpenCV 5.1.0, onnxruntime 1.32.0; the shared development machine with other engineers' jobs beside it:
#   1-minute load 3.1 at the start, 9.3 after the settings, 10.8 at the end (the tracking rungs were streamed last,
#   at the highest load: their absolute times are ~3x those of a run at load 5 a few minutes earlier, 42 / 27 / 20 / 25 ms tracked
#   features at 640 / 480 / 400 / 480 px 16 px-window, with the same ratios between rungs). The governor corrects
#   absolute times online (measured/predicted per stage); the rungs' order and the settings' recalls are what it
#   takes from here.
# Regenerate (MAP_TUM_RPY: hierloc map build --colmap ../shared/data/tum_rpy/map --images ../shared/data/tum_rpy/images --out MAP_TUM_RPY):
#   hierloc calibrate --map MAP_TUM_RPY --images ../shared/data/tum_rpy/images --queries ../shared/data/tum_rpy/queries_with_intrinsics.txt --gt ../shared/data/tum_rpy/queries_gt.txt --threshold 0.05 --frames 48 --stream-frames 60 --out profiles/devices/x86-2core.yaml --name x86-2core
# Matching here is the map's match index (4-8 ms a place at 2,000 keypoints): per_mpair_ms 0.4-1.1, not the
# exact matcher's ~20 of the earlier file (measured on the synthetic DEMO300 scene, 2026-12-17).
# Use it with --budget MS --device x86-2core (or governor.device: x86-2core in a profile).
name: x86-2core
source: hierloc calibrate on MAP_TUM_RPY (48 queries x 15 settings), 2026-12-24,
  load average 9.3
reference_only: false
concurrent: true
network_ms: 54.751
global_search_ms: 0.195
features_base_ms: 11.490505
features_per_mpixel_ms: 220.323389
features_per_kkeypoint_ms: 48.068003
clustering_ms: 0.574
matching:
- epsilon: 0.5
  base_ms: 4.110467
  per_mpair_ms: 0.384887
- epsilon: 3.0
  base_ms: 0.0
  per_mpair_ms: 1.127143
- epsilon: 9.0
  base_ms: 0.128909
  per_mpair_ms: 0.854428
pnp_base_ms: 0.927148
pnp_per_mmatch_iteration_ms: 8.393414
settings:
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3915.0
  matches: 306.5
  pose_iterations_run: 1000.0
  total_ms: 198.924
- num_prior_frames: 5
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9583
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3956.0
  matches: 358.5
  pose_iterations_run: 1000.0
  total_ms: 157.146
- num_prior_frames: 20
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 1.0
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 4131.5
  matches: 327.5
  pose_iterations_run: 1000.0
  total_ms: 170.508
- num_prior_frames: 10
  epsilon: 0.5
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3915.0
  matches: 306.5
  pose_iterations_run: 1000.0
  total_ms: 166.791
- num_prior_frames: 10
  epsilon: 9.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3915.0
  matches: 306.5
  pose_iterations_run: 1000.0
  total_ms: 163.124
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 1000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9583
  keypoints: 1000.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3915.0
  matches: 270.5
  pose_iterations_run: 1000.0
  total_ms: 148.405
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 480
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9583
  keypoints: 978.5
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3915.0
  matches: 267.0
  pose_iterations_run: 1000.0
  total_ms: 117.627
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9375
  keypoints: 574.5
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3915.0
  matches: 188.0
  pose_iterations_run: 1000.0
  total_ms: 76.964
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 1
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3893.5
  matches: 295.5
  pose_iterations_run: 1000.0
  total_ms: 164.083
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9792
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3915.0
  matches: 306.5
  pose_iterations_run: 1000.0
  total_ms: 159.128
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 480
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9792
  keypoints: 978.5
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3898.0
  matches: 252.0
  pose_iterations_run: 1000.0
  total_ms: 109.017
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 320
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9583
  keypoints: 574.5
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3898.0
  matches: 174.5
  pose_iterations_run: 1000.0
  total_ms: 74.766
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: false
  recall: 0.9583
  keypoints: 356.5
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3898.0
  matches: 124.0
  pose_iterations_run: 500.0
  total_ms: 58.373
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: true
  recall: 0.9375
  keypoints: 574.5
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3915.0
  matches: 167.0
  pose_iterations_run: 1000.0
  total_ms: 55.334
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: true
  recall: 0.9375
  keypoints: 356.5
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3898.0
  matches: 109.0
  pose_iterations_run: 500.0
  total_ms: 57.619
tracking_rungs:
- max_keypoints: 0
  resize_max: 0
  search_radius_px: 24.0
  features_ms: 130.735
  matching_ms: 7.972
  pnp_ms: 7.873
  total_ms: 153.937
  recall: 1.0
  tracked_share: 0.7833
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 24.0
  features_ms: 84.588
  matching_ms: 8.539
  pnp_ms: 7.547
  total_ms: 109.065
  recall: 1.0
  tracked_share: 0.8333
- max_keypoints: 0
  resize_max: 400
  search_radius_px: 24.0
  features_ms: 58.421
  matching_ms: 10.683
  pnp_ms: 7.066
  total_ms: 85.274
  recall: 1.0
  tracked_share: 0.7833
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 16.0
  features_ms: 77.47
  matching_ms: 7.467
  pnp_ms: 7.669
  total_ms: 105.165
  recall: 1.0
  tracked_share: 0.8167
