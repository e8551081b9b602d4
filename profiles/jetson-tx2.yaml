# Jetson TX2 / Orin-class board: TensorRT first, the governor holding the paper's frame budget.
base: default
name: jetson-tx2
retrieval:
  providers: [tensorrt, cuda, cpu]
  threads: 4
  tensorrt_fp16: true
  tensorrt_cache_dir: /var/cache/hierloc/tensorrt
governor:
  enabled: true
  frame_budget_ms: 451.0
