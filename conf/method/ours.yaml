# The paper's method: MAPPO, shared actor with an LSTM over the far-to-near sensed entities (SPEC 7).
name: ours
kind: learned
encoder: lstm
checkpoint: formation/policies/shipped/ours.pt   # shipped policy (docs/training.md); eval.checkpoint overrides
