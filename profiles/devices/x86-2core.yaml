# Device cost model written by hierloc calibrate on tum_rpy (48 queries x 15 settings; the first 60 queries in time
# order streamed once per tracking rung, the rungs interleaved frame by frame), 2026-12-24 08:53-08:54 UTC.
# Measured on: AMD EPYC, 2 logical cores, x86_64 (no AVX-512/VNNI), 23.5 GiB, Python 3.11.7, numpy 2.4.6,
#   OpenCV 5.1.0, onnxruntime 1.32.0; nothing else running (1-minute load 1.3-1.7). It replaces the file calibrated
#   at 06:52 UTC: the settings' frames at features.contrast_threshold 0.03, the 320 and 240 px tracking rungs also
#   with windows scaled to their size (16 and 12 px), no optical-flow rung (calibrate --flow-rung measures one).
# Regenerate (MAP_TUM_RPY: hierloc map build --colmap ../shared/data/tum_rpy/map --images ../shared/data/tum_rpy/images --out MAP_TUM_RPY):
#   hierloc calibrate --map MAP_TUM_RPY --images ../shared/data/tum_rpy/images --queries ../shared/data/tum_rpy/queries_with_intrinsics.txt --gt ../shared/data/tum_rpy/queries_gt.txt --threshold 0.05 --frames 48 --stream-frames 60 --out profiles/devices/x86-2core.yaml --name x86-2core
# Use it with --budget MS --device x86-2core (or governor.device: x86-2core in a profile).
name: x86-2core
source: hierloc calibrate on MAP_TUM_RPY (48 queries x 15 settings), 2026-12-24 08:53 UTC,
  load average 1.3-1.7 (a quiet machine)
reference_only: false
concurrent: true
network_ms: 16.132
global_search_ms: 2.568
features_base_ms: 1.548836
features_per_mpixel_ms: 59.868054
features_per_kkeypoint_ms: 10.825317
clustering_ms: 0.491
matching:
- epsilon: 0.5
  base_ms: 0.315615
  per_mpair_ms: 0.173167
- epsilon: 3.0
  base_ms: 0.34368
  per_mpair_ms: 0.1714
- epsilon: 9.0
  base_ms: 0.399951
  per_mpair_ms: 0.141932
pnp_base_ms: 1.041313
pnp_per_mmatch_iteration_ms: 2.435444
settings:
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 1.0
  keypoints: 1022.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3921.0
  matches: 285.0
  pose_iterations_run: 1000.0
  total_ms: 52.354
- num_prior_frames: 5
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9583
  keypoints: 1022.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3922.5
  matches: 283.0
  pose_iterations_run: 1000.0
  total_ms: 41.12
- num_prior_frames: 20
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9583
  keypoints: 1022.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 4065.5
  matches: 243.0
  pose_iterations_run: 1000.0
  total_ms: 36.755
- num_prior_frames: 10
  epsilon: 0.5
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 1.0
  keypoints: 1022.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3921.0
  matches: 285.0
  pose_iterations_run: 1000.0
  total_ms: 36.495
- num_prior_frames: 10
  epsilon: 9.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 1.0
  keypoints: 1022.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3921.0
  matches: 285.0
  pose_iterations_run: 1000.0
  total_ms: 35.404
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 1000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 1.0
  keypoints: 1000.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3922.0
  matches: 254.0
  pose_iterations_run: 1000.0
  total_ms: 35.961
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 480
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 775.5
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3907.5
  matches: 244.0
  pose_iterations_run: 1000.0
  total_ms: 28.398
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 499.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3910.0
  matches: 182.0
  pose_iterations_run: 1000.0
  total_ms: 22.408
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 1
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.9792
  keypoints: 1022.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3901.5
  matches: 254.0
  pose_iterations_run: 1000.0
  total_ms: 39.025
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 1000
  prior_overlap: false
  recall: 1.0
  keypoints: 1022.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3921.0
  matches: 285.0
  pose_iterations_run: 1000.0
  total_ms: 37.944
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 480
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9792
  keypoints: 775.5
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3883.0
  matches: 230.5
  pose_iterations_run: 1000.0
  total_ms: 28.385
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 320
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.9792
  keypoints: 499.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3868.5
  matches: 164.5
  pose_iterations_run: 1000.0
  total_ms: 22.721
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: false
  recall: 0.9583
  keypoints: 309.0
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3880.5
  matches: 109.5
  pose_iterations_run: 500.0
  total_ms: 19.696
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: true
  recall: 0.9375
  keypoints: 499.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3923.5
  matches: 157.5
  pose_iterations_run: 1000.0
  total_ms: 16.629
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: true
  recall: 0.9375
  keypoints: 309.0
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3906.0
  matches: 111.0
  pose_iterations_run: 500.0
  total_ms: 16.028
tracking_rungs:
- max_keypoints: 0
  resize_max: 0
  search_radius_px: 24.0
  features_ms: 26.38
  matching_ms: 2.895
  pnp_ms: 2.267
  total_ms: 34.181
  recall: 0.9667
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 24.0
  features_ms: 18.551
  matching_ms: 2.675
  pnp_ms: 2.191
  total_ms: 25.292
  recall: 1.0
  tracked_share: 0.8167
  kind: features
- max_keypoints: 0
  resize_max: 400
  search_radius_px: 24.0
  features_ms: 13.471
  matching_ms: 2.637
  pnp_ms: 2.163
  total_ms: 20.217
  recall: 1.0
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 480
  search_radius_px: 16.0
  features_ms: 18.296
  matching_ms: 2.443
  pnp_ms: 2.186
  total_ms: 24.916
  recall: 1.0
  tracked_share: 0.7833
  kind: features
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 24.0
  features_ms: 9.059
  matching_ms: 2.62
  pnp_ms: 2.038
  total_ms: 15.338
  recall: 0.9667
  tracked_share: 0.7667
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 24.0
  features_ms: 5.937
  matching_ms: 2.597
  pnp_ms: 1.879
  total_ms: 12.2
  recall: 1.0
  tracked_share: 0.6667
  kind: features
- max_keypoints: 0
  resize_max: 320
  search_radius_px: 16.0
  features_ms: 9.232
  matching_ms: 2.224
  pnp_ms: 1.837
  total_ms: 15.019
  recall: 0.9833
  tracked_share: 0.75
  kind: features
- max_keypoints: 0
  resize_max: 240
  search_radius_px: 12.0
  features_ms: 5.838
  matching_ms: 1.741
  pnp_ms: 1.587
  total_ms: 10.478
  recall: 1.0
  tracked_share: 0.65
  kind: features
