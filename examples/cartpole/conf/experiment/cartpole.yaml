# @package _global_
# The cart-pole with the settings it learns with: pireps-train ... +experiment=cartpole
defaults:
  - override /task: cartpole
  - override /algorithm: pireps_paper   # the paper's PI-REPS, as examples/cartpole/train.py

policy:
  init_std: 10.0          # initial exploration std (N): the swing needs large forces
algorithm:
  num_samples: 400        # N
iterations: 60
eval_every: 10          # an evaluation every 10 iterations (and at 0 and the end)
