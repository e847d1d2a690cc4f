# @package _global_
# One of the methods of Fig. 1a as a sweepable choice: algorithm=pireps_episode with the feedback policy.
defaults:
  - override /algorithm: pireps_episode
