# Local parallel sweeps: `python run.py -m ... hydra/launcher=parallel [hydra.launcher.n_jobs=4]`.
# hydra-joblib-launcher's worker processes; each job uses `threads` torch threads (1, conf/config.yaml),
# so n_jobs is the number of cores the sweep occupies.
defaults:
  - joblib
n_jobs: 2
