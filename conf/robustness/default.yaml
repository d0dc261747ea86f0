# Robustness suite (issue 7): python run.py mode=robustness method=<M> [scenario=<base>] [robustness.episodes=20]
# Every cell runs formation.evaluate.evaluate on episodes 0..episodes-1 of `seed`, with the env options of
# conf/env/default.yaml replaced by the cell's values; the cell (noise 0, delay 0, ideal) of a scenario is
# exactly the plain `mode=eval` of that scenario. Combine several methods' results with
# `python -m formation.robustness <folder>`.
episodes: 100                 # per cell (SPEC 10: 100)
seed: ${eval.seed}
num_envs: ${eval.num_envs}
scenarios:                    # the composed scenario (scenario=...) plus the paper's real-robot arena
  - ${scenario.name}
  - arena
obs_noise: [0.0, 0.05, 0.1]   # std of Gaussian noise on observed positions, m; on velocities the same in m/s
action_delay: [0, 1, 2]       # decisions between choosing a command and executing it
dynamics: [ideal, mecanum]    # ideal velocity integration | Mecanum wheels with PID speed loops (conf/robot)
grid: full                    # full: every combination; axes: the nominal cell plus one factor at a time
figure: true                  # robustness.png (success rate across the grid)
