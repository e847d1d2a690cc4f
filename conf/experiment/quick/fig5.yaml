# @package _global_
# experiment/fig5 with 3 seeds (full: 10), N ∈ {500, 800} (full: also 1500) and 100
# iterations (full: 400). A quad-link iteration costs about four double-link ones; this shows
# the start of the learning curves and the effect of N, not the final policy.
defaults:
  - /experiment/fig5
  - /experiment/base/quick
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweeper:
    params:
      algorithm.num_samples: 500,800
