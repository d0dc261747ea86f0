# @package _global_
# The paper's Table III (the LSTM ablation): ours vs MAPPO with the nearest-entity encoder, on dense.
#   python run.py -m +sweep=table3
#   python -m formation.report multirun/table3/<stamp> --compare-to-paper
hydra:
  sweep:
    dir: multirun/table3/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      method: ours,mappo
      scenario: dense
mode: eval
