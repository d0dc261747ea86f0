# network=wide with fast's LSTM 64: only the MLP is widened (3 x 256). A student width for
# distill.student_network=wide_mlp (the teacher's fast weights grown into it, the same policy at the start):
# its fit costs 1.3-1.7 times fast's on the 2-core CPU, where wide's (LSTM 128 too) costs 2.1-2.6 times
# (benchmarks/bench_distill_fit.py --bf16 --student-network ...; docs/training.md "Session 25"). Not better than
# fast at the hour (docs/results/session25_prereg_wide_mlp.md).
defaults:
  - wide
  - _self_
name: wide_mlp
encoder_hidden: 64
