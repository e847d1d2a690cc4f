# Episode-based PI-REPS: one dual on x_0 whose weights fit every step.
defaults:
  - pireps
  - _self_
weighting: episode
