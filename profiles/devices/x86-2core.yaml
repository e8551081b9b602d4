# Device cost model written by hierloc calibrate (hierloc calibrate on DEMO300_MAP (40 queries x 15 settings), 2026-12-17, load average 4.7).
# Regenerate: hierloc calibrate --map DEMO300_MAP --images DEMO300/images --queries DEMO300/queries_with_intrinsics.txt --gt DEMO300/queries_gt.txt --threshold 0.1 --frames 40 --out profiles/devices/x86-2core.yaml --name x86-2core
# The calibration data: the synthetic demo scene at 60 map / 300 query frames (60 keyframes, 17,372 points), made with
#   python -c "from hierloc.tools.synthetic import generate_scene; generate_scene('DEMO300', num_map_frames=60, num_query_frames=300)"
#   hierloc map build --colmap DEMO300/map --images DEMO300/images --out DEMO300_MAP
# Measured on the shared 2-core x86 development machine at a 1-minute load of 4.7-6.3 (other jobs beside it):
# absolute times are ~2x a quiet run's; the governor corrects them online (measured/predicted per stage).
# Re-measured with the current code (grown places, the mutual check on FLANN above the exact limit). The three
# matching entries are equal within noise (19.8 / 21.3 / 20.3 ms per million keypoint x point pairs at epsilon
# 0.5 / 3 / 9) and so are the epsilon rungs' recalls (0.925): on this scene the places hold at most
# localizer.place_points = 4,000 points, where exact search (matching.exact_points_per_check) runs for epsilon
# 0.5 and 3 and FLANN for epsilon 9 costs the same. The rungs that move this device's cost are resize_max,
# max_keypoints, max_places and the stream overlap (README, "Matching and epsilon": where epsilon pays).
name: x86-2core
source: hierloc calibrate on DEMO300_MAP (40 queries x 15 settings), 2026-12-17, load
  average 4.7
reference_only: false
concurrent: true
network_ms: 252.396
global_search_ms: 0.189
features_base_ms: 0.0
features_per_mpixel_ms: 361.563658
features_per_kkeypoint_ms: 161.294374
clustering_ms: 0.828
matching:
- epsilon: 0.5
  base_ms: 0.0
  per_mpair_ms: 19.795402
- epsilon: 3.0
  base_ms: 0.0
  per_mpair_ms: 21.261516
- epsilon: 9.0
  base_ms: 4.28564
  per_mpair_ms: 20.318302
pnp_base_ms: 5.037414
pnp_per_mmatch_iteration_ms: 9.069748
settings:
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.925
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 7750.0
  matches: 751.0
  pose_iterations_run: 1000.0
  total_ms: 688.855
- num_prior_frames: 5
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.85
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 7117.5
  matches: 685.5
  pose_iterations_run: 1000.0
  total_ms: 510.291
- num_prior_frames: 20
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.95
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 10665.5
  matches: 809.5
  pose_iterations_run: 1000.0
  total_ms: 563.834
- num_prior_frames: 10
  epsilon: 0.5
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.925
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 7750.0
  matches: 751.0
  pose_iterations_run: 1000.0
  total_ms: 467.351
- num_prior_frames: 10
  epsilon: 9.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.925
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 7750.0
  matches: 751.0
  pose_iterations_run: 1000.0
  total_ms: 486.847
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 1000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.925
  keypoints: 1000.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 7750.0
  matches: 580.0
  pose_iterations_run: 1000.0
  total_ms: 404.995
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 480
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.925
  keypoints: 1162.0
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 7750.0
  matches: 643.0
  pose_iterations_run: 1000.0
  total_ms: 372.961
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.925
  keypoints: 690.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 7750.0
  matches: 449.0
  pose_iterations_run: 1000.0
  total_ms: 291.588
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 1
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.7
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3937.0
  matches: 527.0
  pose_iterations_run: 1000.0
  total_ms: 433.377
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.925
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 7750.0
  matches: 751.0
  pose_iterations_run: 1000.0
  total_ms: 557.913
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 480
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.625
  keypoints: 1000.0
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 3819.0
  matches: 482.5
  pose_iterations_run: 1000.0
  total_ms: 323.018
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 320
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.625
  keypoints: 690.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 3819.0
  matches: 326.0
  pose_iterations_run: 1000.0
  total_ms: 296.03
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: false
  recall: 0.6
  keypoints: 477.5
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3819.0
  matches: 245.5
  pose_iterations_run: 500.0
  total_ms: 234.093
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: true
  recall: 0.925
  keypoints: 690.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 7750.0
  matches: 449.0
  pose_iterations_run: 1000.0
  total_ms: 290.811
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: true
  recall: 0.625
  keypoints: 477.5
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 3819.0
  matches: 244.5
  pose_iterations_run: 500.0
  total_ms: 206.613
