# network=fast with twice the width: LSTM 128 (the paper's) and an MLP of 3 x 256, the same observation
# choices. Used as the distillation student (distill.student_network=wide grows the teacher's fast weights
# into it without changing their policy, formation/policies/models.py:widen_actor_state); about 2.5x the
# update cost of fast on this CPU.
defaults:
  - fast
  - _self_
name: wide
encoder_hidden: 128
hidden_dims: [256, 256, 256]
