# network=fast with only the MLP widened: fast's LSTM 64 and an MLP of 3 x 256. A student width for
# distill.student_network=wide_mlp (the teacher's fast weights grown into it, the same policy at the start):
# its fit costs 1.3-1.7 times fast's on the 2-core CPU, where wide's (LSTM 128 too) costs 2.1-2.6 times
# (benchmarks/bench_distill_fit.py --bf16 --student-network ...; docs/training.md "Session 25"). Not better than
# fast at the hour (docs/results/session25_prereg_wide_mlp.md).
name: wide_mlp
encoder_hidden: 64
hidden_dims: [256, 256, 256]
critic_hidden_dims: [128, 128]
activation: relu
relative_velocity: true
approach_features: false
frame: goal
max_entities: 8
bf16: true
num_envs: 300
num_steps: 32
num_learning_epochs: 5
num_mini_batches: 4
