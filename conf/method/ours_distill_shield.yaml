# Beyond the paper: the best deployable combination measured here. The distilled weights (ours_distill)
# behind ours_shield's two masks, the shield looking 1 s ahead at moving obstacles, and the terminal approach:
# within terminal_radius of its slot, once its partners are assembled around it (observed consensus velocity
# at most terminal_consensus_max), an agent takes the available move that ends nearest the slot
# (formation.env.masks.TerminalApproach). Each part was chosen on validation seeds and confirmed by a test
# fixed in advance on fresh seeds (docs/results/session14_prereg.md, session14_prereg_wait.md,
# session15_prereg_edge.md; docs/evaluation.md "Terminal approach").
# mode=export writes all of it into policy.json, and formation.runtime applies it.
defaults:
  - ours_shield
  - _self_
name: ours_distill_shield
checkpoint: formation/policies/shipped/ours_distill.pt
per_scenario:
  arena:   # not distilled in the arena: the field weights there too (as ours_distill, 0 % there); the
    checkpoint: formation/policies/shipped/ours_distill.pt   # 0.5 m and 0.75 m/s below were measured on the field only
    edge_margin: 0.2   # the 0.4 m below was measured on the field only
edge_margin: 0.4             # m: 0.2 m plus twice the grid's largest position noise (docs/results/session15_prereg_edge.md)
shield_moving_horizon: 1.0   # s: dynamic obstacles looked at 1 s ahead (docs/evaluation.md)
terminal_radius: 0.5         # m (docs/results/session14_prereg.md)
terminal_consensus_max: 0.75  # m/s (docs/results/session14_prereg_wait.md)
