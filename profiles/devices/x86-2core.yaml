# Device cost model written by hierloc calibrate on tum_rpy (48 queries x 15 settings; the first 60 queries in time
# order streamed once per tracking rung, the rungs interleaved frame by frame), 2026-12-24 05:20-05:21 UTC.
# Measured on: AMD EPYC, 2 logical cores, x86_64 (no AVX-512/VNNI), 23.5 GiB, Python 3.11.7, numpy 2.4.6,
#   OpenCV 5.1.0, onnxruntime 1.32.0; nothing else running (1-minute load 1.5-1.8). It replaces the file calibrated
#   at 03:15 UTC: SIFT now has both cores beside the network, the second guided pass is seeded, a flow rung is measured.
# Regenerate (MAP_TUM_RPY: hierloc map build --colmap ../shared/data/tum_rpy/map --images ../shared/data/tum_rpy/images --out MAP_TUM_RPY):
#   hierloc calibrate --map MAP_TUM_RPY --images ../shared/data/tum_rpy/images --queries ../shared/data/tum_rpy/queries_with_intrinsics.txt --gt ../shared/data/tum_rpy/queries_gt.txt --threshold 0.05 --frames 48 --stream-frames 60 --out profiles/devices/x86-2core.yaml --name x86-2core
# Use it with --budget MS --device x86-2core (or governor.device: x86-2core in a profile).
name: x86-2core
source: hierloc calibrate on MAP_TUM_RPY (48 queries x 15 settings), 2026-12-24 05:20 UTC,
  load average 1.6 (a quiet machine)
reference_only: false
concurrent: true
network_ms: 15.818
global_search_ms: 2.953
features_base_ms: 1.298293
features_per_mpixel_ms: 65.96648
features_per_kkeypoint_ms: 10.242545
clustering_ms: 0.49
matching:
- epsilon: 0.5
  base_ms: 0.282542
  per_mpair_ms: 0.298233
- epsilon: 3.0
  base_ms: 0.33003
  per_mpair_ms: 0.28888
- epsilon: 9.0
  base_ms: 0.280199
  per_mpair_ms: 0.299416
pnp_base_ms: 1.074246
pnp_per_mmatch_iteration_ms: 2.232408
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
  place_points: 3923.5
  matches: 309.0
  pose_iterations_run: 1000.0
  total_ms: 56.975
- num_prior_frames: 5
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
  place_points: 3920.5
  matches: 329.5
  pose_iterations_run: 1000.0
  total_ms: 44.8
- num_prior_frames: 20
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
  place_points: 3962.5
  matches: 309.5
  pose_iterations_run: 1000.0
  total_ms: 43.099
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
  place_points: 3923.5
  matches: 309.0
  pose_iterations_run: 1000.0
  total_ms: 42.242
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
  place_points: 3923.5
  matches: 309.0
  pose_iterations_run: 1000.0
  total_ms: 41.967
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
  place_points: 3929.5
  matches: 279.5
  pose_iterations_run: 1000.0
  total_ms: 39.355
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 480
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 978.5
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3926.0
  matches: 278.0
  pose_iterations_run: 1000.0
  total_ms: 30.891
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
  place_points: 3924.0
  matches: 191.5
  pose_iterations_run: 1000.0
  total_ms: 23.362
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
  place_points: 3894.0
  matches: 302.5
  pose_iterations_run: 1000.0
  total_ms: 44.956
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
  place_points: 3923.5
  matches: 309.0
  pose_iterations_run: 1000.0
  total_ms: 41.485
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 480
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9583
  keypoints: 978.5
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3889.5
  matches: 261.0
  pose_iterations_run: 1000.0
  total_ms: 30.463
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 320
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9375
  keypoints: 574.5
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3879.0
  matches: 183.0
  pose_iterations_run: 1000.0
  total_ms: 23.52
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
  place_points: 3878.0
  matches: 125.0
  pose_iterations_run: 500.0
  total_ms: 19.399
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: true
  recall: 0.9167
  keypoints: 574.5
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3904.5
  matches: 188.0
  pose_iterations_run: 1000.0
  total_ms: 16.656
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: true
  recall: 0.9583
  keypoints: 356.5
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3883.5
  matches: 120.5
  pose_iterations_run: 500.0
  total_ms: 16.05
tracking_rungs:
- max_keypoints: 0
  resize_max: 0
  search_radius_px: 24.0
  features_ms: 26.24
  matching_ms: 3.887
  pnp_ms: 2.371
  total_ms: 35.164
  recall: 0.9667
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 24.0
  features_ms: 18.568
  matching_ms: 3.559
  pnp_ms: 2.186
  total_ms: 25.963
  recall: 1.0
  tracked_share: 0.8333
  kind: features
- max_keypoints: 0
  resize_max: 400
  search_radius_px: 24.0
  features_ms: 13.442
  matching_ms: 3.542
  pnp_ms: 2.16
  total_ms: 21.603
  recall: 1.0
  tracked_share: 0.8
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 16.0
  features_ms: 18.242
  matching_ms: 3.18
  pnp_ms: 2.304
  total_ms: 25.237
  recall: 1.0
  tracked_share: 0.8167
  kind: features
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 24.0
  features_ms: 9.154
  matching_ms: 3.65
  pnp_ms: 2.043
  total_ms: 16.696
  recall: 0.9667
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 5.833
  matching_ms: 3.407
  pnp_ms: 1.862
  total_ms: 13.439
  recall: 1.0
  tracked_share: 0.6833
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 7.942
  matching_ms: 2.47
  pnp_ms: 1.69
  total_ms: 15.426
  recall: 1.0
  tracked_share: 0.7167
  kind: flow
