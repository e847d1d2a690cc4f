# @package _global_
# Iterative PI control, open loop: the algorithm and its open-loop policy, as one choice that
# a sweep can vary (an algorithm config cannot select the policy itself).
defaults:
  - override /algorithm: pi2_open_loop
  - override /policy: linear_gaussian_open_loop
