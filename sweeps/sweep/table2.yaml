# @package _global_
# The paper's Table II: ours, ORCA-F and APF-F on sparse, medium and dense, eval.episodes (100) episodes
# of eval.seed (0) per cell, the same episodes for every method.
#   python run.py -m +sweep=table2 [hydra/launcher=parallel]
#   python -m formation.report multirun/table2/<stamp> --compare-to-paper
# Command-line values win over these (e.g. method=straight eval.episodes=10 for a quick check).
hydra:
  sweep:
    dir: multirun/table2/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      method: ours,orca_f,apf_f
      scenario: sparse,medium,dense
mode: eval
