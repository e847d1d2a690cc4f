# The default algorithm of pireps-train (beyond the paper, docs/defaults.md): step-based
# PI-REPS (docs/algorithm.md §2, N = 800, ε = 0.9) whose fit pools the neighbouring steps
# t−2 … t+2 (docs/beyond.md §2) for fast learning, and from iteration pooling_switch on pools
# them centred on each step's own weighted means, so the final gains carry no spurious
# feedback from the drift of the nominal path. The switch is set for the default job's 200
# iterations (conf/config.yaml); a run of other length sets algorithm.pooling_switch to its
# last 50 iterations. The paper's algorithm: algorithm=pireps_paper.
defaults:
  - pireps_scheduled
  - _self_
time_pooling: 2              # h: step t is fitted to steps t−2 … t+2 (triangular kernel)
centred_pooling_final: true  # from pooling_switch on: as deviations from each step's own means
pooling_switch: 151          # first iteration of the centred pooling (of 200)
