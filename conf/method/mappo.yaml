# Ablation "MAPPO without LSTM" (SPEC 7): the encoder is the single nearest entity's 4 features.
name: mappo
kind: learned
encoder: nearest
checkpoint: formation/policies/shipped/mappo.pt   # shipped policy (docs/training.md); eval.checkpoint overrides
