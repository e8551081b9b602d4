# The paper's fast corner of Table 5: fewer prior frames and a coarser matcher.
base: default
name: fast
retrieval:
  num_prior_frames: 5
matching:
  epsilon: 9.0
