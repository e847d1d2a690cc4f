# @package _global_
# The cart-pole with the settings it learns with: pireps-train ... +experiment=cartpole
defaults:
  - override /task: cartpole

policy:
  init_std: 10.0          # initial exploration std (N): the swing needs large forces
algorithm:
  num_samples: 400        # N
iterations: 60
