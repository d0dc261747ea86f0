# Beyond the paper: the fast pipeline (docs/training.md "Session 19"). MAPPO behind ours_shield's masks from
# scratch (python run.py mode=train method=ours_shield train.max_minutes=35: the masks as MAPPO's available
# actions), then its own weights distilled out from behind the masks (python run.py mode=distill method=ours
# distill.teacher=ours_shield distill.teacher_checkpoint=<that run>/last.pt), 31 rounds; 90 minutes in all
# on the 2-core CPU. Same network as ours; no mask at run time.
defaults:
  - ours
  - _self_
name: ours_fast
checkpoint: formation/policies/shipped/ours_fast.pt
per_scenario:
  arena:   # not trained in the arena: this is the field policy there
    checkpoint: formation/policies/shipped/ours_fast.pt
