# @package _global_
# Example training sweep over the reward weights a1 (avoid) and a3 (formation) of SPEC 6, with a small
# iteration count: 3 x 2 = 6 short training runs of `ours` on sparse, one folder each.
#   python run.py -m +sweep=reward_weights [hydra/launcher=parallel] [train.iterations=200]
# Each folder holds a checkpoint; evaluate one with
#   python run.py method=ours scenario=sparse eval.checkpoint=multirun/reward_weights/<stamp>/<job>/last.pt
defaults:
  - override /method: ours
  - override /scenario: sparse

hydra:
  sweep:
    dir: multirun/reward_weights/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_avoid${reward.avoid_weight}_formation${reward.formation_weight}
  sweeper:
    params:
      reward.avoid_weight: 25,50,100
      reward.formation_weight: 15,30
mode: train
train:
  iterations: 20
