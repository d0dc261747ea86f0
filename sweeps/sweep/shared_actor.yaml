# @package _global_
# Parameter sharing (one actor for all agents, SPEC 7's default) against separate actors per agent, two
# training seeds each: 2 x 2 = 4 training runs of `ours` from scratch, one folder each (docs/training.md,
# "Session 31", ran the same four trainings one by one for 200 iterations).
#   python run.py -m +sweep=shared_actor [hydra/launcher=parallel] [train.iterations=200]
# Evaluate each folder's checkpoint on the same episodes, then compare them in one table:
#   python run.py method=ours scenario=sparse eval.checkpoint=multirun/shared_actor/<stamp>/<job>/last.pt \
#     eval.label=<job> hydra.run.dir=<folder>/<job>
#   python -m formation.report <folder> --paired <separate job>,<shared job>
defaults:
  - override /method: ours

hydra:
  sweep:
    dir: multirun/shared_actor/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_shared${network.shared_actor}_seed${train.seed}
  sweeper:
    params:
      network.shared_actor: true,false
      train.seed: 31,32
mode: train
train:
  iterations: 20
  progress: false
