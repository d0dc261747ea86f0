"""Hydra multirun configs (Tables II and III, a reward-weight sweep) and launcher presets.

conf/config.yaml puts this folder on Hydra's search path as ``pkg://sweeps``: a package is found through
run.py's own folder on sys.path, so ``python run.py -m +sweep=table2`` works from any working directory
(a relative ``file://sweeps`` would depend on the cwd, and Hydra silently turns ``+sweep=table2`` into a
plain value when the group is not found). Layout: ``sweep/<name>.yaml`` (group ``sweep``) and
``hydra/launcher/<name>.yaml`` (extra launcher presets). See docs/evaluation.md.
"""
