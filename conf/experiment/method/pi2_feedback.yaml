# @package _global_
# One of the methods of Fig. 1a as a sweepable choice: algorithm=pi2_feedback with the feedback policy.
defaults:
  - override /algorithm: pi2_feedback
