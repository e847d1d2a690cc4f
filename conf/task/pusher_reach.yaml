# The 7-DoF arm of gymnasium's Pusher (pusher_v5.xml: shoulder pan/lift, upper-arm roll,
# elbow, forearm roll, wrist flex/roll; |ctrl| <= 2; contacts on), reaching a set of targets:
# each rollout draws the goal body's position (two slide joints of the model, part of the
# state) in a 20 × 20 cm square, and the fingertips must hold 10 cm above it for the last
# 0.5 s. Needs gymnasium installed (pip install 'pireps_torch[robots]'); docs/robots.md.
defaults:
  - mujoco
  - _self_

model: pkg://gymnasium/envs/mujoco/assets/pusher_v5.xml
frame_skip: 5               # the model's Euler at 0.01 s: dt = 0.05 s
horizon: 40                 # 2 s
end_effector: tips_arm      # the fingertips (the body's centre of mass, as gymnasium's reward)
target: goal                # the goal body, wherever the state puts it
target_offset: [0.0, 0.0, 0.1]
target_weight: 10000.0
velocity_weight: 10.0
reward_steps: 10
noise_std: 0.2              # per-step std 0.2/√0.05 = 0.89 of the ±2 ctrl range
initial_qpos: {obj_slidey: 0.5}              # the puck, out of the way
initial_spread: {goal_slidex: 0.1, goal_slidey: 0.1}
success_threshold: 0.05     # 5 cm RMS over the window
