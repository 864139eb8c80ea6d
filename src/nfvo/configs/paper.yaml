# The seed paper's own pipeline: PoseNet's pose as the start of the cheirality layer, the layer alone (no
# patch-depth refinement, no trust region, no other starts), PoseNet's step length pair by pair.
# nfvo track SEQ --config paper --out traj.txt ; every key: docs/CONFIG.md
init: posenet
scale: posenet
posenet: true
previous_start: false
refine: none
max_rotation_change: null
