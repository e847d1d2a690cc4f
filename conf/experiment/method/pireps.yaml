# @package _global_
# One of the methods of Fig. 1a as a sweepable choice: algorithm=pireps with the feedback policy.
defaults:
  - override /algorithm: pireps_paper
