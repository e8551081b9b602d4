# /etc/hierloc/profile.yaml: the robot's profile (install from deploy/robot.yaml, then tune).
# Start from the defaults; TensorRT engines cached where the unit lets the service write.
base: default
name: robot
retrieval:
  providers: [tensorrt, cuda, cpu]
  tensorrt_fp16: true
  tensorrt_cache_dir: /var/cache/hierloc/tensorrt
  # A Jetson shares its memory between CPU and GPU: bound TensorRT's workspace.
  tensorrt_workspace_mb: 1024
