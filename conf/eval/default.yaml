# Evaluation protocol (SPEC 10): every method faces episodes 0..episodes-1 of `seed`.
episodes: 100
seed: 0              # evaluation seed; baselines are tuned on other seeds (>= 1000)
num_envs: 100        # worlds run in parallel (does not change any episode)
record: 5            # episodes 0..record-1 are saved as .npz recordings for the viewer
figure: true         # trajectory PNG of the first recorded episode
greedy: true         # learned policies act by argmax; false: they sample, seeded by `seed` (the same again
                     # for the same seed, num_envs and episodes: the draws follow the rows of the batch)
checkpoint: null     # a learned method's checkpoint; null = the shipped policy
label: null          # the run's name in results.json and report tables (null = method.name); name variants
                     # of one method apart, e.g. eval.label=ours_shield_h1, to compare them with report --paired
