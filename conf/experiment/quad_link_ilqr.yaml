# @package _global_
# The quad-link swing-up (|u| ≤ 20 N·m) from the iLQR feedback law of the task's own model
# and reward (policy/linear_gaussian_ilqr, docs/quad_link.md), refined by the paper's
# step-based PI-REPS update (algorithm/pireps_scheduled): N = 800 and ε = 0.9 up to
# iteration 50, then linearly to N = 3600 and ε = 0.3 by iteration 150; the result is the
# running mean of the policies of iterations 231-330 (average_from); compiled rollouts.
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
  num_samples_final: 3600
  kl_bound_final: 0.3
  schedule_from: 50
  schedule_to: 150
iterations: 330
average_from: 231
eval_every: 10
progress: false
