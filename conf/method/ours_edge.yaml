# Beyond the paper: the shipped ours policy with an available-action mask at the field edge. Moves whose
# next step would carry the agent's centre towards an out-of-bounds line (seen as the sensed wall entities)
# and to within edge_margin of it are removed before the argmax or the sampling; the trained weights are
# ours' (mode=train method=ours_edge trains with the mask as PPO's available actions).
# mode=export marks policy.json so that formation.runtime applies the mask too (docs/evaluation.md "Edge mask").
defaults:
  - ours
  - _self_
name: ours_edge
edge_mask: true
edge_margin: 0.2   # m kept between the stepped centre and the line (sensing noise, a late command; docs/evaluation.md)
