# Self-distillation (formation/policies/distill.py): `python run.py mode=distill method=ours` fits the
# unmasked actor to what distill.teacher decides behind its action masks (DAgger rounds).
teacher: ours_shield     # conf/method/<teacher>.yaml: a learned method with edge_mask and/or shield
teacher_checkpoint: null # null: the teacher method's own checkpoint; else the weights behind its masks
teacher_method: {}       # settings of the teacher method changed for distillation only, e.g.
                         # +distill.teacher_method.shield_moving_horizon=1.0 (a resume must give the same)
init_from: null          # the student's first weights; null = the teacher's checkpoint
student_network: null    # null: the first weights' network; a conf/network name (e.g. wide): grow them into
                         # its widths first (the same policy at the start, more units to fit with)
resume: null             # <run dir>/last.pt: continue after its round, as if the run had not stopped
resume_window: rebuild   # rebuild: re-collect the row window's earlier rounds from the run's round_NN.pt (they
                         # are not stored); empty: go on without them, the generator seeded from the round
                         # (what every resume did before session 24, and does for checkpoints written before it)
seed: 7                  # episodes: 2^31 + seed + 1000 * round (never the evaluation seeds 0 and 1000+)
rounds: 18               # DAgger rounds of this run; a resume (distill.resume) adds this many to the rounds it has
max_minutes: 0           # > 0: stop after the round that brings the clock (elapsed_minutes, a resume's included) to this
                         # (that round ends past it; the run prints the last round that ended inside it)
steps: 300               # steps per world per round (most dense episodes end within 30 s)
num_envs: 300
stages: [[0, 0], [5, 2], [8, 3], [10, 3], [12, 4], [15, 4], [15, 4]]   # densities per world (dense twice;
                         # without the empty world the student dithered at the goal there: 97 % empty)
keep: 1.0                # fraction of the rows the masks did not change that is kept (bind rows: all)
bind_weight: 10.0        # extra weight of the bind rows in the loss
window: 8                # rounds whose rows the student is fitted to (older ones are dropped)
epochs: 2                # passes over the window's rows per round
lr: 1.0e-3
batch_size: 4096
bf16: false              # true (= lstm): the LSTM under bf16 autocast while fitting (network.bf16 does so for MAPPO);
                         # all: the whole forward (the MLP too); logits and loss fp32, and it acts in fp32
validate:                # validation score every `every` rounds and after the last (episodes 0 = off)
  scenario: dense
  seed: 1000
  episodes: 300
  every: 3
