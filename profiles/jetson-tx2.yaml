# Jetson TX2 / Orin-class board: TensorRT first. The paper's TX2 timings (451 ms per frame, its
# Tables 3 and 5: hierloc.governor.PAPER_TX2) are a published reference, not a cost model of any
# board hierloc runs on: the governor stays off until the board is calibrated
# (hierloc-bench calibrate ... --profile jetson-tx2 --out profiles/<board>.yaml) and run with that
# profile and --budget MS.
base: default
name: jetson-tx2
retrieval:
  providers: [tensorrt, cuda, cpu]
  threads: 4
  tensorrt_fp16: true
  tensorrt_cache_dir: /var/cache/hierloc/tensorrt
governor:
  enabled: false
  frame_budget_ms: 451.0
