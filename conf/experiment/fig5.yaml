# @package _global_
# Fig. 5: the quad-link swing-up (|u| ≤ 20 N·m) with several sample counts N, 400 iterations
# as the authors ran it. Step-based PI-REPS (the paper's text says "the episode-based version"
# here; add algorithm=pireps_episode for that reading). The paper: more samples, better policy.
# Full protocol (3 values of N × 10 seeds × 400 iterations; hours on 2 cores):
#   pireps-train +experiment=fig5
# Quick (N ∈ {500, 800}, 3 seeds, 100 iterations):  pireps-train +experiment=quick/fig5
defaults:
  - base/sweep
  - override /task: quad_link
  - override /algorithm: pireps_paper   # the paper's PI-REPS, whatever the default job uses
  - _self_
iterations: 400
eval_every: 10
hydra:
  sweeper:
    params:
      algorithm.num_samples: 500,800,1500
      seed: range(0,10)
