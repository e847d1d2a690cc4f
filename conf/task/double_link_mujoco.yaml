# The paper's double link (task=double_link) as MJCF, stepped by MuJoCo: the same discrete
# map (semi-implicit Euler, 10 substeps; docs/robots.md), the same reward, noise and x_0.
defaults:
  - mujoco
  - _self_

model: pkg://pireps_torch/models/double_link.xml
frame_skip: 10              # timestep 0.0066 s: dt = 0.066 s
horizon: 70
joint_targets: {joint0: 0.0, joint1: 0.0}   # upright
joint_weight: 10000.0
reward_steps: 20
noise_std: 0.7071067811865476   # σ_w = √0.5
initial_qpos: {joint0: 3.141592653589793}   # hanging down
initial_spread: 0.05
initial_velocity_spread: 0.1
success_threshold: 0.15
