# @package _global_
# One training recipe over six training seeds, one folder per seed: six is the fewest runs whose sign test can
# reach p < 0.05 (all six agreeing), which is what a claim about a recipe, not one checkpoint, needs
# (docs/evaluation.md, "Recipes across training runs"). Run it with your change and without:
#   python run.py -m +sweep=seeds method=ours <your override> hydra.sweep.dir=multirun/cand [hydra/launcher=parallel]
#   python run.py -m +sweep=seeds method=ours hydra.sweep.dir=multirun/base
# then evaluate each checkpoint on the same episodes, named by recipe and seed, and compare the recipes:
#   python run.py -m mode=eval method=ours scenario=sparse train.seed=1,2,3,4,5,6 \
#     'eval.checkpoint=multirun/cand/${train.seed}/last.pt' 'eval.label=cand_${train.seed}' \
#     hydra.sweep.dir=multirun/compare 'hydra.sweep.subdir=${eval.label}'        # and the same for base
#   python -m formation.report multirun/compare --paired 'cand_*,base_*'
hydra:
  sweep:
    dir: multirun/seeds/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${train.seed}
  sweeper:
    params:
      train.seed: 1,2,3,4,5,6
mode: train
train:
  progress: false
