# @package _global_
# Quick variant of experiment/fig5 (fits a 2-core machine): 3 seeds (full: 10), N ∈ {500, 800}
# (full: also 1500), 100 iterations (full: 400). A quad-link iteration costs about four
# double-link ones; this shows the start of the learning curves and the effect of N, not the
# final policy.
defaults:
  - /experiment/fig5
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweep:
    dir: multirun/quick/fig5/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      algorithm.num_samples: 500,800
      seed: range(0,3)
