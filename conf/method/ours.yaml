# The paper's method: MAPPO, shared actor with an LSTM over the far-to-near sensed entities (SPEC 7).
name: ours
kind: learned
encoder: lstm
checkpoint: formation/policies/shipped/ours.pt   # shipped policy (docs/training.md); eval.checkpoint overrides
per_scenario:   # the field policy does not transfer to the 0.3-scale arena (0 %): a policy trained there
  arena:        # (python run.py mode=train method=ours scenario=arena, docs/training.md)
    checkpoint: formation/policies/shipped/ours_arena.pt
edge_mask: false   # true: moves that would leave the field are unavailable at evaluation (method=ours_edge)
shield: false      # true: moves that would run into a sensed agent or obstacle are unavailable (method=ours_shield)
terminal_radius: null  # m: near its slot, the available move ending nearest it (null: off; docs/evaluation.md)
terminal_consensus_max: null  # m/s: park only while the observed consensus velocity is at most this (null: always)
