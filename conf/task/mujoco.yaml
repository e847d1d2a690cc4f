# Any MuJoCo model (MJCF or URDF) as a task: pireps-train task=mujoco task.model=<file> ...
# Keys are RobotTask's constructor arguments (pireps_torch.tasks.robot; docs/robots.md).
_target_: pireps_torch.tasks.robot.RobotTask
model: null                 # required: a file, or pkg://<installed package>/<path>.xml
frame_skip: 1               # MuJoCo steps per control step: dt = frame_skip × the model's timestep
horizon: 100                # T control steps
nthread: null               # MuJoCo rollout threads (null: the cores this process may use)
joint_targets: null         # {joint: target qpos} of hinge/slide joints
joint_weight: 0.0           # w_q on Σ_j (q_j − q*_j)²
velocity_weight: 0.0        # w_v on q̇ᵀq̇
end_effector: null          # a site or body (its centre of mass)
target: null                # [x, y, z], or a site/body whose position is the target
target_offset: [0.0, 0.0, 0.0]
target_weight: 0.0          # w_p on |p − p*|²
energy_target: null         # E* (J), or {joint: qpos}: the energy of that pose at rest
energy_weight: 0.0          # w_E on (E − E*)², E = kinetic + potential (MuJoCo's)
reward_steps: 1             # the costs apply to the last this many states
velocity_steps: null        # the velocity cost on the last this many only (null: all reward_steps)
final_steps: 0              # the costs of the last this many states ...
final_scale: 1.0            # ... are multiplied by this
noise_std: 1.0              # σ_w per actuator (ctrl units per √s): Σ_ε = σ_w²/dt · I
temperature: 1.0            # λ (R = λ Σ_ε⁻¹)
initial_qpos: null          # {joint: qpos} replacing the model's qpos0
initial_spread: 0.0         # ± uniform on joint positions: one value, or {joint: half-width}
initial_velocity_spread: 0.0
success_threshold: 0.05     # RMS error (m with an end effector, else rad or m) of a success
success_steps: null         # the final states the success test scores (null: the reward window)
dtype: ${dtype}
device: ${device}
