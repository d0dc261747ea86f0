# The paper's method: MAPPO, shared actor with an LSTM over the far-to-near sensed entities (SPEC 7).
name: ours
kind: learned
encoder: lstm
checkpoint: null          # shipped policy (set once trained); eval.checkpoint overrides
