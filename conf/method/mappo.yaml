# Ablation "MAPPO without LSTM" (SPEC 7): the encoder is the single nearest entity's 4 features.
name: mappo
kind: learned
encoder: nearest
checkpoint: null          # shipped policy (set once trained); eval.checkpoint overrides
