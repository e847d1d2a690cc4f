# Cart-pole swing-up (examples/cartpole/cartpole.py). Keys are CartPoleTask's constructor
# arguments; _target_ is found on PYTHONPATH (run from the repository root with
# PYTHONPATH=examples/cartpole, see examples/cartpole/README.md).
_target_: cartpole.CartPoleTask
cart_mass: 1.0            # M (kg)
pole_mass: 0.5            # m (kg), a point mass at the pole's end
pole_length: 0.6          # l (m), pivot to the pole's mass
force_limit: 20.0         # |f| (N), saturation inside the dynamics
cart_friction: 0.1        # N·s/m
pole_friction: 0.01       # N·m·s
dt: 0.05                  # control step (s)
horizon: 80               # T control steps (4 s)
substeps: 5               # semi-implicit Euler steps per control step
noise_std: 0.5            # σ_w, Σ_ε = σ_w²/dt (per-step force std 2.24 N)
temperature: 1.0          # λ
angle_weight: 1000.0      # reward −(w_p p² + w_θ θ² + w_v θ̇²) on the last reward_steps states
position_weight: 100.0
velocity_weight: 10.0
reward_steps: 30
initial_spread: 0.05      # x_0: θ ∈ π ± 0.05, p, ṗ, θ̇ ∈ ±0.05
success_threshold: 0.1    # RMS angle (rad) of a successful rollout
rail_limit: 1.0           # |p| (m) a successful rollout keeps to
dtype: ${dtype}
device: ${device}
