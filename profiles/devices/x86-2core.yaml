# Device cost model written by hierloc calibrate on tum_rpy (48 queries x 15 settings; the first 60 queries in time
# order streamed once per tracking rung, the rungs interleaved frame by frame), 2026-12-24 09:13-09:14 UTC.
# Measured on: AMD EPYC, 2 logical cores, x86_64 (no AVX-512/VNNI), 23.5 GiB, Python 3.11.7, numpy 2.4.6,
#   OpenCV 5.1.0, onnxruntime 1.32.0; nothing else running (1-minute load 1.1-1.7). It replaces the file calibrated
#   at 06:52 UTC: the 320 and 240 px tracking rungs also with windows scaled to their size (16 and 12 px), no
#   optical-flow rung (calibrate --flow-rung measures one), the background check's network at nice 19.
# Regenerate (MAP_TUM_RPY: hierloc map build --colmap ../shared/data/tum_rpy/map --images ../shared/data/tum_rpy/images --out MAP_TUM_RPY):
#   hierloc calibrate --map MAP_TUM_RPY --images ../shared/data/tum_rpy/images --queries ../shared/data/tum_rpy/queries_with_intrinsics.txt --gt ../shared/data/tum_rpy/queries_gt.txt --threshold 0.05 --frames 48 --stream-frames 60 --out profiles/devices/x86-2core.yaml --name x86-2core
# Use it with --budget MS --device x86-2core (or governor.device: x86-2core in a profile).
name: x86-2core
source: hierloc calibrate on MAP_TUM_RPY (48 queries x 15 settings), 2026-12-24 09:13 UTC,
  load average 1.1-1.7 (a quiet machine)
reference_only: false
concurrent: true
network_ms: 17.273
global_search_ms: 2.497
features_base_ms: 2.784752
features_per_mpixel_ms: 65.105628
features_per_kkeypoint_ms: 10.290936
clustering_ms: 0.488
matching:
- epsilon: 0.5
  base_ms: 0.123477
  per_mpair_ms: 0.17665
- epsilon: 3.0
  base_ms: 0.460073
  per_mpair_ms: 0.133502
- epsilon: 9.0
  base_ms: 0.348862
  per_mpair_ms: 0.178259
pnp_base_ms: 1.133818
pnp_per_mmatch_iteration_ms: 2.010497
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
  total_ms: 56.585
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
  total_ms: 44.675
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
  total_ms: 41.383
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
  total_ms: 42.319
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
  total_ms: 43.377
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
  total_ms: 39.789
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
  total_ms: 31.749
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
  total_ms: 24.605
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
  total_ms: 44.285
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
  total_ms: 42.146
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
  total_ms: 31.062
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
  total_ms: 24.534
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
  total_ms: 20.44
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
  total_ms: 16.321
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
  total_ms: 17.196
tracking_rungs:
- max_keypoints: 0
  resize_max: 0
  search_radius_px: 24.0
  features_ms: 25.078
  matching_ms: 2.874
  pnp_ms: 2.226
  total_ms: 32.15
  recall: 0.9667
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 24.0
  features_ms: 18.079
  matching_ms: 2.682
  pnp_ms: 2.205
  total_ms: 24.595
  recall: 1.0
  tracked_share: 0.8167
  kind: features
- max_keypoints: 0
  resize_max: 400
  search_radius_px: 24.0
  features_ms: 12.865
  matching_ms: 2.479
  pnp_ms: 2.165
  total_ms: 19.102
  recall: 1.0
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 16.0
  features_ms: 17.839
  matching_ms: 2.532
  pnp_ms: 2.308
  total_ms: 23.935
  recall: 1.0
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 24.0
  features_ms: 8.578
  matching_ms: 2.433
  pnp_ms: 2.107
  total_ms: 15.001
  recall: 0.9667
  tracked_share: 0.7667
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 5.332
  matching_ms: 2.704
  pnp_ms: 1.853
  total_ms: 11.685
  recall: 1.0
  tracked_share: 0.6667
  kind: features
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 16.0
  features_ms: 8.349
  matching_ms: 2.206
  pnp_ms: 2.001
  total_ms: 13.815
  recall: 0.9833
  tracked_share: 0.75
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 12.0
  features_ms: 5.295
  matching_ms: 1.748
  pnp_ms: 1.64
  total_ms: 10.021
  recall: 1.0
  tracked_share: 0.65
  kind: features
