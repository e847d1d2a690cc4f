# @package _global_
# Quick variant of experiment/fig4a (fits a 2-core machine): 3 seeds (full: 10), σ_w ∈ {0.05, 0.25, √0.5} (full: also 0.025, 0.1, 0.5), 100 iterations as the full protocol.
defaults:
  - /experiment/fig4a
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweep:
    dir: multirun/quick/fig4a/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      task.noise_std: 0.05,0.25,0.7071067811865476
      seed: range(0,3)
