# @package _global_
# Fig. 3b: the initial exploration Σ_0 = init_std² I (double link, step-based, N = 800).
# "Noise only": init_std = min_std = 0.001 N·m, so that the control noise (σ_w/√dt ≈ 2.75 N·m
# per step) is all the exploration at the start. The paper: noise only converges very slowly.
# Full protocol (5 values × 10 seeds × 100 iterations):  pireps-train +experiment=fig3b
# Quick (init_std ∈ {0.001, 1, 4}, 3 seeds, 50 iterations):  pireps-train +experiment=quick/fig3b
defaults:
  - base/sweep
  - override /algorithm: pireps_paper   # the paper's PI-REPS, whatever the default job uses
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweeper:
    params:
      policy.init_std: 0.001,0.25,1.0,2.0,4.0
      seed: range(0,10)
