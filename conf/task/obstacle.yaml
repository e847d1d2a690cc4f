# Two equally good solutions: a point mass passes a disk on the left or on the right
# (pireps_torch.tasks.bimodal; tools/mixture_demo.py). Keys are ObstacleTask's arguments.
_target_: pireps_torch.tasks.ObstacleTask
dt: 0.1
horizon: 30
goal_distance: 2.0         # the goal (0, 2) m, reached at rest
obstacle_position: 1.0     # the disk's centre (0, 1) m
obstacle_radius: 0.5
goal_weight: 200.0
velocity_weight: 20.0
obstacle_weight: 200.0     # penalty w·max(0, 1 − d²/r²) on every state
goal_steps: 5
goal_tolerance: 0.2
noise_std: 0.1             # σ_w, Σ_ε = σ_w²/dt · I (per-step force std 0.32 N)
temperature: 1.0
initial_spread: 0.01
dtype: ${dtype}
device: ${device}
