# @package _global_
# experiment/fig4a with 3 seeds (full: 10) and σ_w ∈ {0.05, 0.25, √0.5} (full: also 0.025,
# 0.1, 0.5), 100 iterations as the full protocol.
defaults:
  - /experiment/fig4a
  - /experiment/base/quick
  - _self_
hydra:
  sweeper:
    params:
      task.noise_std: 0.05,0.25,0.7071067811865476
