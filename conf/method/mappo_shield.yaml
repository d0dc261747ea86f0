# The ablation (mappo: no LSTM) with ours_shield's two action masks: what the shield gives a policy that sees
# only the nearest entity (docs/evaluation.md "Collision shield"). Weights: mappo's.
defaults:
  - mappo
  - _self_
name: mappo_shield
edge_mask: true
edge_margin: 0.2
shield: true
shield_horizon: 0.5
shield_margin: 0.1
shield_moving_horizon: null
shield_moving_min_speed: null
