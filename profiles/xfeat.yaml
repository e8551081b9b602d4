# XFeat local features (Potje et al., CVPR 2024) instead of SIFT: a small network that runs on the
# accelerator (TensorRT/CUDA under the retrieval section's providers) or on the CPU (ONNX Runtime).
# Maps must be built with this profile too: a SIFT map is refused (and the reverse).
base: default
name: xfeat
features:
  kind: xfeat
  max_keypoints: 2000
  resize_max: 640
  xfeat_model: default  # the shipped models/xfeat_WxH.onnx for the working size (640x480, 640x416, 640x352, 640x192)
  detection_threshold: 0.05
