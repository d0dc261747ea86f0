# Ablation "MAPPO without LSTM" (SPEC 7): the encoder is the single nearest entity's 4 features.
name: mappo
kind: learned
encoder: nearest
checkpoint: formation/policies/shipped/mappo.pt   # shipped policy (docs/training.md); eval.checkpoint overrides
edge_mask: false   # true: moves that would leave the field are unavailable at evaluation (docs/evaluation.md)
shield: false      # true: moves that would run into a sensed agent or obstacle are unavailable (docs/evaluation.md)
terminal_radius: null  # m: near its slot, the available move ending nearest it (null: off; docs/evaluation.md)
terminal_consensus_max: null  # m/s: park only while the observed consensus velocity is at most this (null: always)
