# The authors' MATLAB model of the double link (docs/algorithm.md §5 "toolbox"): inertia
# m (l² + 1e-4)/3 about the centre of mass, explicit Euler with 1e-4 s substeps, the command
# clipped before the noise is added, velocity weights 1e3. Slow; for comparison only.
defaults:
  - double_link
  - _self_
inertia: toolbox
integrator: euler
substeps: 660             # dt / 1e-4
velocity_weight: 1000.0
clip_command: true
