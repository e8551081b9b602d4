# Device cost model written by hierloc calibrate on tum_rpy (48 queries x 15 settings; the first 60 queries in time
# order streamed once per tracking rung, the rungs interleaved frame by frame), 2026-12-24 03:15-03:16 UTC.
# Measured on: AMD EPYC, 2 logical cores, x86_64 (no AVX-512/VNNI), 23.5 GiB, Python 3.11.7, numpy 2.4.6,
#   OpenCV 5.1.0, onnxruntime 1.32.0; nothing else running (1-minute load 1.0-1.4). This replaces the file
#   calibrated at load 9-12 earlier the same day.
# Regenerate (MAP_TUM_RPY: hierloc map build --colmap ../shared/data/tum_rpy/map --images ../shared/data/tum_rpy/images --out MAP_TUM_RPY):
#   hierloc calibrate --map MAP_TUM_RPY --images ../shared/data/tum_rpy/images --queries ../shared/data/tum_rpy/queries_with_intrinsics.txt --gt ../shared/data/tum_rpy/queries_gt.txt --threshold 0.05 --frames 48 --stream-frames 60 --out profiles/devices/x86-2core.yaml --name x86-2core
# Use it with --budget MS --device x86-2core (or governor.device: x86-2core in a profile).
name: x86-2core
source: hierloc calibrate on MAP_TUM_RPY (48 queries x 15 settings), 2026-12-24 03:15 UTC,
  load average 1.1 (a quiet machine)
reference_only: false
concurrent: true
network_ms: 15.224
global_search_ms: 4.09
features_base_ms: 0.0
features_per_mpixel_ms: 89.013481
features_per_kkeypoint_ms: 18.340807
clustering_ms: 0.487
matching:
- epsilon: 0.5
  base_ms: 0.248248
  per_mpair_ms: 0.316024
- epsilon: 3.0
  base_ms: 1.155694
  per_mpair_ms: 0.372571
- epsilon: 9.0
  base_ms: 1.114197
  per_mpair_ms: 0.221049
pnp_base_ms: 1.154437
pnp_per_mmatch_iteration_ms: 2.215164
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
  total_ms: 73.109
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
  total_ms: 64.186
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
  total_ms: 61.767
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
  total_ms: 61.172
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
  total_ms: 62.778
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
  total_ms: 57.326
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
  total_ms: 43.171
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
  total_ms: 24.898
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
  total_ms: 63.317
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
  total_ms: 62.687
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
  total_ms: 41.358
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
  total_ms: 24.763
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
  total_ms: 21.43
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
  total_ms: 22.434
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
  total_ms: 16.682
tracking_rungs:
- max_keypoints: 0
  resize_max: 0
  search_radius_px: 24.0
  features_ms: 26.925
  matching_ms: 4.037
  pnp_ms: 3.021
  total_ms: 35.877
  recall: 1.0
  tracked_share: 0.7833
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 24.0
  features_ms: 19.094
  matching_ms: 3.663
  pnp_ms: 2.946
  total_ms: 27.533
  recall: 1.0
  tracked_share: 0.8333
- max_keypoints: 0
  resize_max: 400
  search_radius_px: 24.0
  features_ms: 13.794
  matching_ms: 3.715
  pnp_ms: 2.891
  total_ms: 22.362
  recall: 1.0
  tracked_share: 0.8
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 16.0
  features_ms: 18.763
  matching_ms: 3.239
  pnp_ms: 3.029
  total_ms: 27.235
  recall: 1.0
  tracked_share: 0.8167
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 24.0
  features_ms: 8.885
  matching_ms: 3.746
  pnp_ms: 2.681
  total_ms: 17.743
  recall: 0.9667
  tracked_share: 0.7667
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 5.817
  matching_ms: 3.55
  pnp_ms: 2.514
  total_ms: 14.607
  recall: 1.0
  tracked_share: 0.6833
