# @package _global_
# Quick variant of experiment/fig3b (fits a 2-core machine): 3 seeds (full: 10), init_std ∈ {0.001, 1, 4} (full: also 0.25, 2), 50 iterations (full: 100).
defaults:
  - /experiment/fig3b
  - _self_
iterations: 50
eval_every: 5
hydra:
  sweep:
    dir: multirun/quick/fig3b/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      policy.init_std: 0.001,1.0,4.0
      seed: range(0,3)
