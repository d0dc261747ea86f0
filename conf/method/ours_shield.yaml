# Beyond the paper: the shipped ours policy with two available-action masks, applied before the argmax or
# the sampling: the edge mask of ours_edge, and a collision shield that removes the moves which, with every
# sensed agent and obstacle keeping its observed velocity, would come within shield_margin of contact in the
# next shield_horizon seconds (a velocity-obstacle veto; the policy still chooses among what is left). The
# shipped weights are ours'; mode=train method=ours_shield trains with both masks inside PPO. mode=export
# marks policy.json so that formation.runtime applies both (docs/evaluation.md "Collision shield").
defaults:
  - ours_edge
  - _self_
name: ours_shield
shield: true
shield_horizon: 0.5   # s looked ahead; 0.2-0.7 s gave 84-88 % on validation dense, 1-2 s more timeouts
shield_margin: 0.1    # m kept free before contact
shield_moving_horizon: null  # s looked ahead at moving obstacles first, >= shield_horizon (null: off)
shield_moving_min_speed: null  # m/s: only dynamic obstacles at least this fast get that horizon (null: all)
