# Formation: `python run.py method=<ours|mappo|orca_f|apf_f|straight> scenario=<empty|sparse|medium|dense|extreme>`
defaults:
  - env: default
  - scenario: dense
  - reward: paper
  - network: fast
  - method: straight
  - train: default
  - eval: default
  - robot: mecanum
  - robustness: default
  - distill: default
  - _self_

mode: eval          # eval | train | distill | export | robustness
seed: 0             # training seed (evaluation uses eval.seed)
device: cpu
viewer:
  live: false       # stream world 0 and the success chart to a browser while training/evaluating
  host: 127.0.0.1   # localhost only unless told otherwise
  port: 8081
threads: 1          # torch threads; 2 only on an otherwise idle machine (PERF-NOTES)
export:             # mode=export (declared, so a mistyped option fails instead of being ignored)
  random_init: false  # true: export a randomly initialised network (to test the deployment chain before training)

hydra:
  run:
    dir: outputs/${mode}/${method.name}_${scenario.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${scenario.name}
  # sweeps/ (a package found through run.py's folder): `+sweep=table2|table3|reward_weights` and the
  # launcher preset `hydra/launcher=parallel`; see docs/evaluation.md.
  searchpath:
    - pkg://sweeps
