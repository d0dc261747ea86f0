# network=fast with twice the width: LSTM 128 (the paper's) and an MLP of 3 x 256, with fast's observation
# choices. The shipped distilled policy's network: distill.student_network=wide grows the teacher's fast
# weights into it without changing their policy (models.widen_actor_state, docs/training.md "Session 8").
name: wide
encoder_hidden: 128
hidden_dims: [256, 256, 256]
critic_hidden_dims: [128, 128]
activation: relu
relative_velocity: true
approach_features: false
shared_actor: true        # one actor for every agent (parameter sharing, SPEC 7); false: one actor per agent
frame: goal
max_entities: 8
bf16: true
num_envs: 300
num_steps: 32
num_learning_epochs: 5
num_mini_batches: 4
