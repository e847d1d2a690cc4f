# The authors' MATLAB model of the quad link (docs/algorithm.md §5 "toolbox"): as the double-link
# toolbox variant, with dt = 0.033 s, no friction and initial spread ±0.01.
# The authors used ε = 0.6 here: add algorithm.kl_bound=0.6.
defaults:
  - quad_link
  - _self_
dt: 0.033
friction: 0.0
inertia: toolbox
integrator: euler
substeps: 330             # dt / 1e-4
velocity_weight: 1000.0
initial_angle_spread: 0.01
initial_velocity_spread: 0.01
clip_command: true
