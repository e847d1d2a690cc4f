# @package _global_
# experiment/fig3b with 3 seeds (full: 10), init_std ∈ {0.001, 1, 4} (full: also 0.25, 2) and
# 50 iterations (full: 100).
defaults:
  - /experiment/fig3b
  - /experiment/base/quick
  - _self_
iterations: 50
hydra:
  sweeper:
    params:
      policy.init_std: 0.001,1.0,4.0
