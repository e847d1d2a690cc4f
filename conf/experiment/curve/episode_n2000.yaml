# @package _global_
# A curve of Fig. 1b as one sweepable choice: episode-based PI-REPS with N = 2000.
defaults:
  - override /algorithm: pireps_episode
algorithm:
  num_samples: 2000
