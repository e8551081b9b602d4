# Device cost model written by hierloc calibrate on tum_rpy (48 queries x 15 settings; the first 60 queries in time
# order streamed once per tracking rung, the six rungs interleaved frame by frame), 2026-12-24 02:03-02:06 UTC.
# Measured on: AMD EPYC, 2 logical cores, x86_64 (no AVX-512/VNNI), 23.5 GiB, Python 3.11.7, numpy 2.4.6,
#   OpenCV 5.1.0, onnxruntime 1.32.0; the shared development machine with other engineers' jobs beside it, 1-minute
#   load 9.3 at the start and 11.8 at the end: absolute times are ~2-3x those of a run at load 5 (tracked features
#   at 640 / 480 / 400 px: 116 / 71 / 53 ms here, 42 / 27 / 20 ms at load 5 ten minutes earlier, the same ratios
#   between rungs). The governor corrects absolute times online (measured/predicted per stage); the order of the
#   rungs and the settings' recalls are what it takes from here. Recalibrate on a quiet machine when one is free.
# Regenerate (MAP_TUM_RPY: hierloc map build --colmap ../shared/data/tum_rpy/map --images ../shared/data/tum_rpy/images --out MAP_TUM_RPY):
#   hierloc calibrate --map MAP_TUM_RPY --images ../shared/data/tum_rpy/images --queries ../shared/data/tum_rpy/queries_with_intrinsics.txt --gt ../shared/data/tum_rpy/queries_gt.txt --threshold 0.05 --frames 48 --stream-frames 60 --out profiles/devices/x86-2core.yaml --name x86-2core
# Matching here is the map's match index (4-8 ms a place at 2,000 keypoints when quiet): per_mpair_ms ~1, not the
# exact matcher's ~20 of the earlier file (measured on the synthetic DEMO300 scene, 2026-12-17).
# Use it with --budget MS --device x86-2core (or governor.device: x86-2core in a profile).
name: x86-2core
source: hierloc calibrate on MAP_TUM_RPY (48 queries x 15 settings), 2026-12-24,
  load average 11.8
reference_only: false
concurrent: true
network_ms: 83.533
global_search_ms: 0.196
features_base_ms: 24.303714
features_per_mpixel_ms: 682.001139
features_per_kkeypoint_ms: 25.81531
clustering_ms: 0.59
matching:
- epsilon: 0.5
  base_ms: 3.005437
  per_mpair_ms: 0.822507
- epsilon: 3.0
  base_ms: 0.0
  per_mpair_ms: 1.919447
- epsilon: 9.0
  base_ms: 0.0
  per_mpair_ms: 0.996176
pnp_base_ms: 1.255817
pnp_per_mmatch_iteration_ms: 13.289088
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
  total_ms: 392.654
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
  total_ms: 306.699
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
  total_ms: 287.76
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
  total_ms: 274.799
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
  total_ms: 266.364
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
  total_ms: 277.893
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
  total_ms: 209.516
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
  total_ms: 134.149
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
  total_ms: 309.392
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
  total_ms: 296.861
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
  total_ms: 209.815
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
  total_ms: 133.313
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
  total_ms: 108.868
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
  total_ms: 103.948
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
  total_ms: 100.216
tracking_rungs:
- max_keypoints: 0
  resize_max: 0
  search_radius_px: 24.0
  features_ms: 116.235
  matching_ms: 6.418
  pnp_ms: 7.351
  total_ms: 136.371
  recall: 1.0
  tracked_share: 0.7833
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 24.0
  features_ms: 70.574
  matching_ms: 7.778
  pnp_ms: 3.47
  total_ms: 91.099
  recall: 1.0
  tracked_share: 0.8333
- max_keypoints: 0
  resize_max: 400
  search_radius_px: 24.0
  features_ms: 52.895
  matching_ms: 7.234
  pnp_ms: 3.41
  total_ms: 75.289
  recall: 1.0
  tracked_share: 0.7833
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 16.0
  features_ms: 73.91
  matching_ms: 6.664
  pnp_ms: 5.091
  total_ms: 96.73
  recall: 1.0
  tracked_share: 0.8167
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 24.0
  features_ms: 33.916
  matching_ms: 7.644
  pnp_ms: 3.019
  total_ms: 54.848
  recall: 0.9667
  tracked_share: 0.75
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 21.753
  matching_ms: 7.238
  pnp_ms: 4.003
  total_ms: 41.47
  recall: 1.0
  tracked_share: 0.7167
