# Device cost model written by hierloc calibrate on tum_rpy (48 queries x 15 settings; the first 60 queries in time
# order streamed once per tracking rung, the rungs interleaved frame by frame), 2026-12-24 06:52-06:53 UTC.
# Measured on: AMD EPYC, 2 logical cores, x86_64 (no AVX-512/VNNI), 23.5 GiB, Python 3.11.7, numpy 2.4.6,
#   OpenCV 5.1.0, onnxruntime 1.32.0; nothing else running (1-minute load 0.6-1.5). It replaces the file calibrated
#   at 05:20 UTC: guided matching scans a cell's keypoints four at a time, the vocabulary's assignment and search
#   run on both cores, the retrieval fuses the thumbnail per query.
# Regenerate (MAP_TUM_RPY: hierloc map build --colmap ../shared/data/tum_rpy/map --images ../shared/data/tum_rpy/images --out MAP_TUM_RPY):
#   hierloc calibrate --map MAP_TUM_RPY --images ../shared/data/tum_rpy/images --queries ../shared/data/tum_rpy/queries_with_intrinsics.txt --gt ../shared/data/tum_rpy/queries_gt.txt --threshold 0.05 --frames 48 --stream-frames 60 --out profiles/devices/x86-2core.yaml --name x86-2core
# Use it with --budget MS --device x86-2core (or governor.device: x86-2core in a profile).
name: x86-2core
source: hierloc calibrate on MAP_TUM_RPY (48 queries x 15 settings), 2026-12-24 06:52 UTC,
  load average 0.6-1.5 (a quiet machine)
reference_only: false
concurrent: true
network_ms: 16.033
global_search_ms: 2.669
features_base_ms: 1.676635
features_per_mpixel_ms: 65.165188
features_per_kkeypoint_ms: 10.580163
clustering_ms: 0.485
matching:
- epsilon: 0.5
  base_ms: 0.1832
  per_mpair_ms: 0.231144
- epsilon: 3.0
  base_ms: 0.327746
  per_mpair_ms: 0.205672
- epsilon: 9.0
  base_ms: 0.33723
  per_mpair_ms: 0.2064
pnp_base_ms: 1.061735
pnp_per_mmatch_iteration_ms: 2.251254
settings:
- num_prior_frames: 10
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
  place_points: 3918.0
  matches: 313.5
  pose_iterations_run: 1000.0
  total_ms: 56.879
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
  place_points: 3916.0
  matches: 323.0
  pose_iterations_run: 1000.0
  total_ms: 44.549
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
  place_points: 4085.5
  matches: 290.5
  pose_iterations_run: 1000.0
  total_ms: 42.711
- num_prior_frames: 10
  epsilon: 0.5
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 1.0
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3918.0
  matches: 313.5
  pose_iterations_run: 1000.0
  total_ms: 41.963
- num_prior_frames: 10
  epsilon: 9.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 1.0
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3918.0
  matches: 313.5
  pose_iterations_run: 1000.0
  total_ms: 41.497
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 1000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 1000.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3925.0
  matches: 279.5
  pose_iterations_run: 1000.0
  total_ms: 39.15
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
  place_points: 3948.5
  matches: 302.0
  pose_iterations_run: 1000.0
  total_ms: 31.782
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9583
  keypoints: 574.5
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3900.5
  matches: 187.5
  pose_iterations_run: 1000.0
  total_ms: 23.43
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
  place_points: 3903.0
  matches: 305.0
  pose_iterations_run: 1000.0
  total_ms: 45.216
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 1000
  prior_overlap: false
  recall: 1.0
  keypoints: 1356.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3918.0
  matches: 313.5
  pose_iterations_run: 1000.0
  total_ms: 42.744
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 480
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9375
  keypoints: 978.5
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3874.5
  matches: 266.5
  pose_iterations_run: 1000.0
  total_ms: 30.891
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
  place_points: 3877.5
  matches: 180.0
  pose_iterations_run: 1000.0
  total_ms: 23.443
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
  place_points: 3884.0
  matches: 121.5
  pose_iterations_run: 500.0
  total_ms: 19.969
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: true
  recall: 0.8958
  keypoints: 574.5
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3919.0
  matches: 184.0
  pose_iterations_run: 1000.0
  total_ms: 16.989
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: true
  recall: 0.9792
  keypoints: 356.5
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3890.0
  matches: 116.5
  pose_iterations_run: 500.0
  total_ms: 16.068
tracking_rungs:
- max_keypoints: 0
  resize_max: 0
  search_radius_px: 24.0
  features_ms: 24.407
  matching_ms: 2.897
  pnp_ms: 2.261
  total_ms: 32.111
  recall: 0.9667
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 24.0
  features_ms: 17.351
  matching_ms: 2.749
  pnp_ms: 2.165
  total_ms: 23.648
  recall: 1.0
  tracked_share: 0.8167
  kind: features
- max_keypoints: 0
  resize_max: 400
  search_radius_px: 24.0
  features_ms: 12.107
  matching_ms: 2.527
  pnp_ms: 2.077
  total_ms: 18.863
  recall: 1.0
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 16.0
  features_ms: 16.732
  matching_ms: 2.464
  pnp_ms: 2.166
  total_ms: 23.35
  recall: 1.0
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 24.0
  features_ms: 8.312
  matching_ms: 2.63
  pnp_ms: 2.006
  total_ms: 14.863
  recall: 0.9667
  tracked_share: 0.7667
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 5.271
  matching_ms: 2.498
  pnp_ms: 1.718
  total_ms: 11.468
  recall: 1.0
  tracked_share: 0.6667
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 6.982
  matching_ms: 1.659
  pnp_ms: 1.549
  total_ms: 12.201
  recall: 1.0
  tracked_share: 0.7
  kind: flow
