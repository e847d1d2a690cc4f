# A double integrator with quadratic state cost: p* is known in closed form (docs/algorithm.md §6).
_target_: pireps_torch.tasks.double_integrator
dt: 0.1
horizon: 25
position_cost: 20.0
velocity_cost: 2.0
noise_std: 0.5
temperature: 1.0
initial_position: 1.0
initial_std: 0.2
dtype: ${dtype}
device: ${device}
