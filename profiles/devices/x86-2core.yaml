# Device cost model written by hierloc-bench calibrate (hierloc-bench calibrate on DEMO300_MAP (40 queries x 15 settings), 2026-12-15, load average 10.6).
# Regenerate: hierloc-bench calibrate --map DEMO300_MAP --images DEMO300/images --queries DEMO300/queries_with_intrinsics.txt --gt DEMO300/queries_gt.txt --threshold 0.1 --frames 40 --out profiles/devices/x86-2core.yaml
# The calibration data: the synthetic demo scene at 60 map / 300 query frames, made with
#   python -c "from hierloc.synthetic import generate_scene; generate_scene('DEMO300', num_map_frames=60, num_query_frames=300)"
#   hierloc map build --colmap DEMO300/map --images DEMO300/images --out DEMO300_MAP
# Measured on a shared 2-core x86 machine under a heavy load (load average ~11): absolute times are
# several times a quiet run of the same code; the governor corrects them online (measured/predicted per stage).
# Stale since the mutual check runs on FLANN (2026-12-16, branch eps): this calibration ran every
# epsilon on the exact path (the default rule: mutual), so the three device.matching entries and the
# epsilon 0.5 / 3 / 9 settings differ only by noise. Now places above 2,600 points (epsilon 9) and
# 6,400 (epsilon 3) run FLANN + the exact reverse check: re-run the calibration above before trusting them.
# (Moved here from profiles/x86-2core.yaml on 2026-12-17 when device tables became files of their own; the table is unchanged.)
name: x86-2core
source: hierloc-bench calibrate on DEMO300_MAP (40 queries x 15 settings), 2026-12-15,
  load average 10.6
reference_only: false
concurrent: true
network_ms: 131.423
global_search_ms: 0.242
features_base_ms: 47.966401
features_per_mpixel_ms: 384.074324
features_per_kkeypoint_ms: 60.211726
clustering_ms: 0.287
matching:
- epsilon: 0.5
  base_ms: 5.769119
  per_mpair_ms: 12.535901
- epsilon: 3.0
  base_ms: 22.305827
  per_mpair_ms: 10.967026
- epsilon: 9.0
  base_ms: 16.147388
  per_mpair_ms: 11.208648
pnp_base_ms: 7.302854
pnp_per_mmatch_iteration_ms: 37.837297
settings:
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.875
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 5457.5
  matches: 753.0
  pose_iterations_run: 250.0
  total_ms: 462.289
- num_prior_frames: 5
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.825
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3550.0
  matches: 703.5
  pose_iterations_run: 250.0
  total_ms: 336.308
- num_prior_frames: 20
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
  place_points: 9177.0
  matches: 806.0
  pose_iterations_run: 250.0
  total_ms: 440.852
- num_prior_frames: 10
  epsilon: 0.5
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.875
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 5457.5
  matches: 753.0
  pose_iterations_run: 250.0
  total_ms: 361.828
- num_prior_frames: 10
  epsilon: 9.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.875
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 5457.5
  matches: 753.0
  pose_iterations_run: 250.0
  total_ms: 373.913
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 1000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.875
  keypoints: 1000.0
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 5457.5
  matches: 579.0
  pose_iterations_run: 250.0
  total_ms: 333.029
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 480
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.875
  keypoints: 1162.0
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 5457.5
  matches: 657.5
  pose_iterations_run: 250.0
  total_ms: 297.393
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.875
  keypoints: 690.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 5457.5
  matches: 423.5
  pose_iterations_run: 250.0
  total_ms: 239.615
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 1
  pose_iterations: 10000
  prior_overlap: false
  recall: 0.65
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 3662.0
  matches: 532.5
  pose_iterations_run: 250.0
  total_ms: 345.296
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 640
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.875
  keypoints: 1504.5
  working_mpixels: 0.3072
  places_tried: 1.0
  place_points: 5457.5
  matches: 753.0
  pose_iterations_run: 250.0
  total_ms: 385.785
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 480
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.6
  keypoints: 1000.0
  working_mpixels: 0.1728
  places_tried: 1.0
  place_points: 2555.0
  matches: 484.5
  pose_iterations_run: 250.0
  total_ms: 239.289
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 320
  max_keypoints: 1000
  max_places: 1
  pose_iterations: 1000
  prior_overlap: false
  recall: 0.6
  keypoints: 690.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 2555.0
  matches: 349.0
  pose_iterations_run: 250.0
  total_ms: 195.319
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
  place_points: 2555.0
  matches: 248.5
  pose_iterations_run: 250.0
  total_ms: 162.372
- num_prior_frames: 10
  epsilon: 3.0
  resize_max: 320
  max_keypoints: 2000
  max_places: 0
  pose_iterations: 10000
  prior_overlap: true
  recall: 0.875
  keypoints: 690.0
  working_mpixels: 0.0768
  places_tried: 1.0
  place_points: 5457.5
  matches: 430.5
  pose_iterations_run: 250.0
  total_ms: 229.572
- num_prior_frames: 5
  epsilon: 9.0
  resize_max: 240
  max_keypoints: 500
  max_places: 1
  pose_iterations: 500
  prior_overlap: true
  recall: 0.6
  keypoints: 477.5
  working_mpixels: 0.0432
  places_tried: 1.0
  place_points: 2555.0
  matches: 219.5
  pose_iterations_run: 250.0
  total_ms: 160.822
