# The default algorithm of pireps-train (beyond the paper, docs/defaults.md): step-based
# PI-REPS (docs/algorithm.md §2, N = 800, ε = 0.9) whose fit pools the neighbouring steps
# t−2 … t+2 (docs/beyond.md §2) for fast learning up to iteration pooling_switch − 1, and
# from pooling_switch on fits each step to its own samples, the paper's update, so the final
# gains carry neither pooling's drift nor its smoothing across steps; from the same iteration
# on it draws N = 1600 rollouts, so that those gains are fitted to twice the samples (the
# rare rollouts that never swing up become about six times rarer, docs/defaults.md). The switch
# is set for the default job's 150 iterations (conf/config.yaml): a run of another length
# moves it with algorithm.pooling_switch, algorithm.schedule_from and algorithm.schedule_to
# (its last 50 iterations). The paper's algorithm: algorithm=pireps_paper.
defaults:
  - pireps_scheduled
  - _self_
time_pooling: 2          # h: step t is fitted to steps t−2 … t+2 (triangular kernel) …
time_pooling_final: 0    # … and to its own samples only from pooling_switch on (the paper's fit)
pooling_switch: 101      # first iteration of the paper's fit (of 150)
num_samples_final: 1600  # N from schedule_to on (N = 800 before)
schedule_from: 100       # last iteration at N = 800 …
schedule_to: 101         # … and the first at N = 1600: the same iteration as the switch
