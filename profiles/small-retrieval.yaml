# default with the retrieval network at a 288x384 input instead of 480x640 (issue 31): for a CPU where
# the network dominates the frame. Same weights; its own descriptor space, so a map for this profile is
# built with it (`hierloc map build --profile small-retrieval`) and a 480x640 map is refused.
# Localization recall on tum_rpy / kitti07 and place recall on tum_rpy_split as default's; Nordland
# (summer vs winter) R@10 24.4 -> 16.1 %: not for maps that must survive appearance change
# (docs/DECISIONS.md, retrieval.model).
base: default
name: small-retrieval
retrieval:
  model: default@288x384
