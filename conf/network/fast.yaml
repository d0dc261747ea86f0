# Default for this 2-core CPU, chosen by measurement (docs/training.md, benchmarks/bench_train.py):
# LSTM 64 over the 8 nearest entities with bf16 autocast, 300 worlds x 32 steps, 5 epochs x 4
# minibatches of 7,200 rows. Same layer structure as the paper's (FC 128 + 2 x 128, critic 128-128).
# Observation choices measured against the paper's world-frame, absolute-velocity input (docs/training.md).
name: fast
encoder_hidden: 64        # LSTM hidden size (GA3C-CADRL: 64; paper: 128)
hidden_dims: [128, 128, 128]
critic_hidden_dims: [128, 128]
activation: relu
relative_velocity: true   # entity velocity minus own velocity (paper: as observed)
approach_features: false  # + time of closest approach and miss distance per entity (docs/training.md)
shared_actor: true        # one actor for every agent (parameter sharing, SPEC 7); false: one actor per agent
frame: goal               # goal-aligned frame, exact for the 8 directions (models.canonical_own); paper: world
max_entities: 8           # K nearest sensed entities (env default 16; dense worlds average ~10 in range)
bf16: true                # bf16 autocast for the LSTM only; logits, log-probs, ratios, losses stay fp32
num_envs: 300             # paper: 300 worlds
num_steps: 32             # rollout length per iteration
num_learning_epochs: 5    # paper: 15 (update time is linear in epochs x minibatches)
num_mini_batches: 4       # 28,800 agent rows per iteration -> 7,200 rows per minibatch
