# default with the keyframes' 32x24 thumbnails fused into the global retrieval (issue 32): for a map
# whose queries come in another season or light than its keyframes. (1 - w) x the network's cosine +
# w x the thumbnail's, w = 0.7 (chosen on the first half of the shared Nordland stretch). Nordland
# (winter vs summer) R@5 15.1 % (network) and 51.3 % (thumbnail) -> 56.2 %, 56.5 % on the half not
# used to choose w. Indoors it costs: on tum_rpy_split the place recall of the prior frames falls 0.93 -> 0.86
# and MNV+SIFT Recall @ 5 cm 85.7 -> 83.2 % (docs/DECISIONS.md, retrieval.thumbnail_weight). The map needs
# the thumbnails: `hierloc map build` stores them; `hierloc map refit-retrieval MAP --images DIR` adds them
# to an older map (one without them falls back to the network alone, and says so).
# The default's adaptive fusion (no fixed w, each query weighs the two) reaches 54.5 % on that held-out half and
# keeps the indoor prior; this fixed w trades the indoor prior for 2 points more across seasons (docs/DECISIONS.md).
base: default
name: seasons
retrieval:
  thumbnail_fusion: fixed
  thumbnail_weight: 0.7
