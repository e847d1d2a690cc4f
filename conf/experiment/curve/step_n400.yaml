# @package _global_
# A curve of Fig. 1b as one sweepable choice (the quick sweep runs three of the six
# combinations of the full one): step-based PI-REPS with N = 400.
defaults:
  - override /algorithm: pireps_paper
algorithm:
  num_samples: 400
