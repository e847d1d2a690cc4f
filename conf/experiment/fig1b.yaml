# @package _global_
# Fig. 1b: step-based vs episode-based PI-REPS with several sample counts N (double link).
# The paper: episode-based with N = 2000 reaches what step-based reaches with N = 400.
# Full protocol (2 × 3 values of N × 10 seeds × 100 iterations):  pireps-train +experiment=fig1b
# Quick (step N = 400, episode N ∈ {400, 2000}; 3 seeds):       pireps-train +experiment=quick/fig1b
defaults:
  - base/sweep
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweeper:
    params:
      algorithm: pireps_paper,pireps_episode
      algorithm.num_samples: 400,800,2000
      seed: range(0,10)
