# @package _global_
# Quick variant of experiment/fig1b (fits a 2-core machine): 3 seeds (full: 10) and the three
# curves the claim needs, step-based N = 400 and episode-based N = 400 and 2000 (full: both
# weightings × N ∈ {400, 800, 2000}; step-based N = 2000 alone would cost more than the rest).
# Standalone rather than built on experiment/fig1b: a sweep key cannot be removed by a merge.
iterations: 100
eval_every: 5
progress: false
hydra:
  mode: MULTIRUN
  sweep:
    dir: multirun/quick/fig1b/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      +experiment/curve: step_n400,episode_n400,episode_n2000
      seed: range(0,3)
