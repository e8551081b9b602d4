# XFeat local features (Potje et al., CVPR 2024) instead of SIFT: a small network that runs on the
# accelerator (TensorRT/CUDA under the retrieval section's providers) or on the CPU (ONNX Runtime).
# Maps must be built with this profile too: a SIFT or RootSIFT map is refused (and the reverse).
# Matching (ratio 0.8 + mutual check, medoid descriptors) and pose (USAC, pooled places) are the
# default's: they are generic over the descriptor; RootSIFT is SIFT's only and is off here.
base: default
name: xfeat
features:
  kind: xfeat
  root_sift: false  # SIFT only (the default turns it on); refused together with kind: xfeat
  max_keypoints: 2000
  rich_inliers: 0  # no per-frame cap: XFeat's graph costs the same at any budget (the cap saves SIFT's descriptors, issue 31)
  resize_max: 640
  # the network sees the working image at 1.25x (templering 640x480 -> an 800x576 input): measured
  # against 1.0, recall at the first threshold rose on templering .62 -> .71, kitti_b .60 -> .84,
  # virtual_gallery .50 -> .75 (herzjesu 1.0 both), for 1.4-1.6x the feature time (models/README.md)
  xfeat_input_scale: 1.25
  xfeat_model: default  # the shipped models/xfeat_WxH.onnx for the network input (800x576/512/448/224 at 1.25; 640x480/416/352/192 at 1)
  detection_threshold: 0.05
  xfeat_subpixel: true  # refine keypoints to sub-pixel (3x3 centroid on the heatmap); the reference: integer pixels
build:
  # each point also described from its keyframes shrunk to 0.7x (points_descriptor_scaled); the query
  # is matched against both scales: virtual_gallery's queries that see the walls at 0.64-0.77x their
  # keyframes' scale went from 1 to 2 of 4 within 5 cm (0.5 as well: no further gain, more matching)
  descriptor_scales: [0.7]
stream:
  resize_max: 0  # XFeat's graphs are fixed-size: tracked frames keep the profile's size (the default tracks SIFT at 480)
