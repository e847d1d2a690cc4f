# Double-link swing-up (docs/algorithm.md §5). Keys are SwingUpTask's constructor arguments.
_target_: pireps_torch.tasks.SwingUpTask
num_links: 2
dt: 0.066
horizon: 70
torque_limit: 10.0
friction: 0.025
link_length: 1.0
link_mass: 1.0
inertia: rod              # rod: m l²/12 about the centre of mass | toolbox: m (l² + 1e-4)/3
integrator: semi_implicit_euler
substeps: 10
noise_std: 0.7071067811865476   # σ_w = √0.5, Σ_ε = σ_w²/dt · I
temperature: 1.0          # λ
angle_weight: 10000.0
velocity_weight: 0.0
reward_steps: 20
initial_angle_spread: 0.05
initial_velocity_spread: 0.1
success_threshold: 0.15
clip_command: false
compile: false            # true: torch.compile the dynamics' substep loop (pays for large N, docs/performance.md)
dtype: ${dtype}
device: ${device}
