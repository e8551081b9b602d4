# The paper's Jetson TX2 setting, kept as a labelled REFERENCE (Sarlin et al. 2018, Tables 3 and 5:
# 451 ms per frame at N=10, epsilon=3; hierloc.localize.governor.PAPER_TX2), not a profile for a supported
# board: a TX2 runs JetPack 4 (Python 3.6) and cannot run hierloc (Python >= 3.10); see
# deploy/README.md's support matrix. The governor stays off: the paper's timings are not a cost
# model of any board hierloc runs on. For a robot, start from deploy/robot.yaml and calibrate on
# the board (hierloc calibrate ... --out devices/BOARD.yaml), then run with --budget MS --device devices/BOARD.yaml.
base: default
name: paper-tx2-reference
retrieval:
  providers: [tensorrt, cuda, cpu]
  threads: 4
  tensorrt_fp16: true
  tensorrt_cache_dir: /var/cache/hierloc/tensorrt
governor:
  enabled: false
  frame_budget_ms: 451.0
