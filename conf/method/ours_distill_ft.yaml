# Beyond the paper: the distilled policy (ours_distill) trained on with MAPPO. 200 PPO iterations on dense
# with sparse/medium replay, the policy acting unmasked, from the shipped ours_distill weights: PPO on the
# paper's reward with the wall penalty, a failure penalty and an edge danger term, a KL anchor to the start
# (train.anchor_kl=0.5) and a shield loss (train.shield_loss=1.0: probability on the moves ours_distill_shield's
# masks would veto is penalised). Its last training stage is MAPPO, where ours_distill's is supervised; on 2,700
# fresh episodes it holds the distilled policy's level (docs/training.md "Session 16",
# docs/results/session16_prereg_shield_loss.md). No mask at run time.
defaults:
  - ours_distill
  - _self_
name: ours_distill_ft
checkpoint: formation/policies/shipped/ours_distill_ft.pt
per_scenario:
  arena:   # not trained in the arena: the field weights there too (0 %, as ours_distill's)
    checkpoint: formation/policies/shipped/ours_distill_ft.pt
