# The paper's sizes (SPEC 7/8): LSTM 128 over 16 entity slots, FC 128 + 2 x 128, critic 128-128;
# 300 worlds x 64 steps, 15 epochs x 4 minibatches, fp32. About 200-240 s per iteration on the
# 2-core CPU (PERF-NOTES): meant for a GPU.
name: paper
encoder_hidden: 128       # LSTM hidden size (method=mappo has no LSTM: nearest entity's 4 features)
hidden_dims: [128, 128, 128]
critic_hidden_dims: [128, 128]
activation: relu
relative_velocity: false  # entity velocity as observed (absolute); true: minus own velocity
approach_features: false  # + time of closest approach and miss distance per entity (docs/training.md)
shared_actor: true        # one actor for every agent (parameter sharing, SPEC 7); false: one actor per agent
frame: world              # world axes as observed; goal: goal-aligned 45-degree frame
max_entities: null        # K; null = env.max_entities (16)
bf16: false
num_envs: 300
num_steps: 64
num_learning_epochs: 15
num_mini_batches: 4
