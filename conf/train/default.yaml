# MAPPO training (SPEC 8). `python run.py mode=train method=ours` (method=mappo for the ablation).
# The cost recipe (worlds, rollout length, epochs, minibatches) lives in the network group, because it
# was chosen together with the network size by measurement (docs/training.md); a number set here wins.
iterations: 3000          # total PPO iterations; a resumed run continues up to this count
max_minutes: 0            # wall-clock budget in minutes (0 = none): stops with a checkpoint
num_envs: null            # worlds (x num_agents rows in rsl-rl's batch); null = the network group's (300, the paper's)
num_steps: null           # rollout steps per world per iteration; null = the network group's (fast: 32; paper: 64)
seed: null                # null = the top-level seed
threads: null             # null = the top-level threads (2 only on an otherwise idle machine)
device: null              # null = the top-level device
reward_scale: null        # rewards x this before PPO. null: 1.0 from scratch (session 32 measured it against 0.01,
                          # the value of every run before it), and for train.resume / train.init_from the
                          # checkpoint's own (0.01 for older checkpoints): its critic is in those units
save_interval: 5          # iterations between atomic writes of last.pt
keep_every: 0             # > 0: also keep a snapshot it<NNNN>.pt every this many iterations (to validate later)
resume: null              # path of a checkpoint (last.pt) to continue a killed run in its folder
init_from: null           # a checkpoint whose weights start a new run (fine-tuning; fresh optimiser and count)
critic_warmup: 0          # first iterations update only the critic (for init_from: its critic knew another policy)
anchor_kl: 0.0            # > 0: PPO's loss gains this x KL(anchor || actor), keeping a fine-tune near its start
anchor_checkpoint: null   # the anchor policy's weights; null = train.init_from's (a resume keeps its own;
                          # refused with anchor_kl=0, where it would be ignored)
shield_loss: 0.0          # > 0: PPO's loss gains this x -log(1 - P(moves shield_loss_from's masks veto)); the policy
                          # acts unmasked and learns to leave those moves (docs/training.md, Session 16); a method
                          # with masks (ours_shield) acts behind them and the term reads its logits before them
                          # (Session 18)
shield_loss_from: ours_distill_shield   # conf/method/<name> whose edge mask and shield define the vetoed moves
out_dir: null             # null = the Hydra run folder
progress: true            # tqdm bar (false: one summary line every log_every iterations)
log_every: 10
ppo:                      # rsl-rl PPO arguments (SPEC 8: paper values)
  learning_rate: 5.0e-4
  schedule: fixed         # rsl-rl's default is adaptive; the paper's is a fixed 5e-4
  num_learning_epochs: null   # null = the network group's (fast: 5; paper: 15)
  num_mini_batches: null      # null = the network group's (4)
  clip_param: 0.2
  gamma: 0.99
  lam: 0.95
  entropy_coef: 0.001     # 0.01 plateaued at 0.38 stage-1 success; 0.001 broke the plateau (docs/training.md)
  value_loss_coef: 1.0
  use_clipped_value_loss: false   # clipping in raw units would fight the value normalisation
  max_grad_norm: 1.0
  value_norm: true        # PopArt value normalisation in the critic (FormationPPO)
curriculum:
  enabled: true
  threshold: 0.8          # move on when the stage's training success rate reaches this
  min_episodes: 300       # episodes played at the current stage before it may be judged
  window: 400             # success rate over the last this many episodes of the stage
  replay: 0.2             # fraction of worlds drawing an earlier stage (against forgetting)
  # (dynamic, static) per stage, in small steps up to the scenario's counts (dense 15 + 4);
  # stages above the training scenario are dropped and the scenario itself is the last stage.
  stages: [[0, 0], [1, 0], [1, 1], [2, 1], [3, 1], [4, 1], [4, 2], [5, 2], [6, 2], [7, 2], [8, 3],
           [9, 3], [10, 3], [11, 3], [12, 4], [13, 4], [14, 4], [15, 4]]
bc:                       # warm start: behaviour cloning on expert demonstrations (formation/policies/bc.py)
  enabled: false          # measured slower than from scratch in this form (docs/training.md)
  expert: orca_f          # conf/method/<expert>.yaml
  num_envs: 300
  steps: 200              # demonstration steps per world (worlds at random curriculum stages)
  epochs: 8
  batch_size: 4096
  lr: 1.0e-3
  critic_warmup: 10       # first PPO iterations train only the critic (actor restored after each update)
