# The acrobot of dm_control's suite (only the elbow is actuated, |ctrl| <= 1, gear 2: 2 N·m),
# swung up from hanging down: dm_control's own reward shape, the tip's distance to the
# model's target site (0, 0, 4) on every state (a quadratic cost here), with a small cost on
# the joint velocities as MuJoCo MPC's acrobot task has (weights 50 : 1 there, 100 : 2 here),
# and the paper's success test on the final states (docs/algorithm.md §5): the tip within
# 0.2 m RMS of the target over the last 20 states (2 s). Needs dm_control installed
# (pip install 'pireps_torch[robots]'); docs/robots.md. No PI-REPS run catches and holds
# it yet: final-window weights (velocity_steps, final_steps/final_scale), an energy cost
# (energy_target, energy_weight) and a mixture policy were tried there, with numbers.
defaults:
  - mujoco
  - _self_

model: pkg://dm_control/suite/acrobot.xml
frame_skip: 10              # the model's RK4 at 0.01 s: dt = 0.1 s
horizon: 100                # 10 s, dm_control's time limit (2 N·m pumps for several swings)
end_effector: tip
target: target              # the site at the top, (0, 0, 4)
target_weight: 100.0
velocity_weight: 2.0        # without it the policy pumps past the top and spins (docs/robots.md)
reward_steps: 101           # every state
noise_std: 0.05             # per-step std 0.05/√0.1 = 0.16 of the ±1 ctrl range; at 0.1 even
                            # the upright LQR keeps only 1 rollout in 4 within 0.2 m (docs/robots.md)
initial_qpos: {shoulder: 3.141592653589793}  # hanging down
initial_spread: 0.05
initial_velocity_spread: 0.1
success_threshold: 0.2      # m, dm_control's target radius
success_steps: 20
