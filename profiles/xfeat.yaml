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
  resize_max: 640
  xfeat_model: default  # the shipped models/xfeat_WxH.onnx for the working size (640x480, 640x416, 640x352, 640x192)
  detection_threshold: 0.05
  xfeat_subpixel: true  # refine keypoints to sub-pixel (3x3 centroid on the heatmap); the reference: integer pixels
