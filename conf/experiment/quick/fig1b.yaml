# @package _global_
# experiment/fig1b with 3 seeds (full: 10) and the three curves the claim needs, step-based
# N = 400 and episode-based N = 400 and 2000 (full: both weightings × N ∈ {400, 800, 2000};
# step-based N = 2000 alone would cost more than the rest). It sweeps other keys than the full
# sweep (a sweep key cannot be removed by a merge), so it extends what fig1b extends.
defaults:
  - /experiment/base/sweep
  - _self_
  - /experiment/base/quick
iterations: 100
eval_every: 5
hydra:
  sweeper:
    params:
      +experiment/curve: step_n400,episode_n400,episode_n2000
      seed: range(0,3)
