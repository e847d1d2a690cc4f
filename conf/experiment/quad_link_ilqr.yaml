# @package _global_
# The quad-link swing-up (|u| ≤ 20 N·m) from the iLQR feedback law of the task's own model
# and reward (policy/linear_gaussian_ilqr, docs/quad_link.md), refined by the paper's
# step-based PI-REPS update (ε = 0.9) with N = 800 up to iteration 50, rising to 2400 by
# iteration 100 (algorithm/pireps_scheduled), compiled rollouts.
# One seed:  OMP_NUM_THREADS=1 pireps-train +experiment=quad_link_ilqr seed=0
defaults:
  - override /task: quad_link
  - override /policy: linear_gaussian_ilqr
  - override /algorithm: pireps_scheduled
  - _self_
task:
  compile: true
policy:
  init_std: 0.5
  solver:
    iterations: 200
algorithm:
  num_samples: 800
  num_samples_final: 2400
  schedule_from: 50
  schedule_to: 100
iterations: 330
eval_every: 10
progress: false
