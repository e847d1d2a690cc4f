# @package _global_
# experiment/fig3a with 3 seeds (full: 10) and ε ∈ {0.3, 0.9, 3} (full: also 0.1, 1.5),
# 100 iterations as the full protocol.
defaults:
  - /experiment/fig3a
  - /experiment/base/quick
  - _self_
hydra:
  sweeper:
    params:
      algorithm.kl_bound: 0.3,0.9,3.0
