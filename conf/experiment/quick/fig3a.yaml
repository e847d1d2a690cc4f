# @package _global_
# Quick variant of experiment/fig3a (fits a 2-core machine): 3 seeds (full: 10), ε ∈ {0.3, 0.9, 3} (full: also 0.1, 1.5), 100 iterations as the full protocol.
defaults:
  - /experiment/fig3a
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweep:
    dir: multirun/quick/fig3a/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      algorithm.kl_bound: 0.3,0.9,3.0
      seed: range(0,3)
