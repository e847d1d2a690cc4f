# @package _global_
# Fig. 3a: the KL bound ε (double link, step-based, N = 800). The paper: large ε converges
# fast but stops exploring too soon, small ε converges slowly; ε = 0.9 is best.
# Full protocol (5 values × 10 seeds × 100 iterations):  pireps-train +experiment=fig3a
# Quick (ε ∈ {0.3, 0.9, 3}, 3 seeds, 100 iterations):     pireps-train +experiment=quick/fig3a
defaults:
  - base/sweep
  - override /algorithm: pireps_paper   # the paper's PI-REPS, whatever the default job uses
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweeper:
    params:
      algorithm.kl_bound: 0.1,0.3,0.9,1.5,3.0
      seed: range(0,10)
