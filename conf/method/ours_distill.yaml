# Beyond the paper: the ours policy after self-distillation (python run.py mode=distill method=ours,
# formation/policies/distill.py, docs/training.md "Session 7" to "Session 10"): the shipped ours weights,
# fitted in DAgger rounds to what ours_shield decides behind its edge mask and collision shield, then grown
# into network=wide (LSTM 128, MLP 3 x 256; the checkpoint carries its sizes) and fitted further on 1,500
# worlds per round, last to session 6's masked fine-tune behind the same masks. No mask at
# run time: the weights themselves learned most of what the masks removed (the shield on top:
# method=ours_shield eval.checkpoint=formation/policies/shipped/ours_distill.pt).
defaults:
  - ours
  - _self_
name: ours_distill
checkpoint: formation/policies/shipped/ours_distill.pt
per_scenario:
  arena:   # not distilled in the arena: this is the field policy there (0 %, as ours' field policy)
    checkpoint: formation/policies/shipped/ours_distill.pt
