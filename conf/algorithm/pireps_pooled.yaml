# Step-based PI-REPS whose fit pools each step's weighted samples with those of the
# neighbouring steps (beyond the paper, docs/beyond.md); no entropy bound. The option that
# meets the default task's bar. Everything else as algorithm/pireps_paper.
defaults:
  - pireps_paper
  - _self_
time_pooling: 2           # h: step t is fitted to steps t−h … t+h, triangular kernel (0: the paper)
