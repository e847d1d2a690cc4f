# Episode-based PI-REPS: one dual on x_0 whose weights fit every step.
defaults:
  - pireps_paper
  - _self_
weighting: episode
