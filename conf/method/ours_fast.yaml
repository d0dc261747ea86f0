# Beyond the paper: the fast pipeline, 54.9 minutes of training from scratch on the 2-core CPU (docs/training.md
# "Session 21"). MAPPO behind ours_shield's masks from scratch (python run.py mode=train method=ours_shield
# train.max_minutes=30 train.keep_every=50: the masks as MAPPO's available actions), the snapshot that scored
# best behind the masks (it0300.pt, 20.4 min) as the teacher, then its weights distilled out from behind the
# masks (python run.py mode=distill method=ours distill.teacher=ours_shield
# distill.teacher_checkpoint=<that run>/it0300.pt distill.max_minutes=38.29), round 23. Same network as ours;
# no mask at run time. Session 19's 90-minute ours_fast: formation/policies/retired/ours_fast_s19.pt.
defaults:
  - ours
  - _self_
name: ours_fast
checkpoint: formation/policies/shipped/ours_fast.pt
per_scenario:
  arena:   # not trained in the arena: this is the field policy there
    checkpoint: formation/policies/shipped/ours_fast.pt
