# @package _global_
# The acrobot swing-up (task=acrobot, dm_control's model) from a time-varying LQR that tracks
# a nominal swing-up and catch (tools/acrobot_nominal.py: built backwards in time), refined by
# the paper's step-based PI-REPS update (docs/robots.md). The law is computed on the
# linearisation of the torch-native stand-in of the MuJoCo task (tasks/torch_native.py: the
# same MJCF with MuJoCo's RK4); PI-REPS rolls out in MuJoCo. The costs of the last 20
# states (the success window) weigh ×30, so that holding the catch outweighs being high
# earlier.
#   python tools/acrobot_nominal.py --out runs/acrobot_nominal.pt
#   OMP_NUM_THREADS=1 pireps-train +experiment=acrobot_tracking seed=0
defaults:
  - override /task: acrobot
  - override /policy: linear_gaussian
  - override /algorithm: pireps_paper
  - _self_
task:
  nthread: 1
  final_steps: 20
  final_scale: 30.0
policy:
  # LinearGaussianPolicy's keys, and the tracking law's (pireps_torch/algorithms/ilqr.py,
  # tracking_law: state cost diag(state_weight), control cost R = λΣ_ε⁻¹, docs/algorithm.md §1)
  _target_: pireps_torch.algorithms.ilqr.tracking_policy
  init_std: 0.3
  task: ${task}
  trajectory: runs/acrobot_nominal.pt   # relative to the directory pireps-train runs in
  state_weight: [30.0, 30.0, 3.0, 3.0]  # Q's diagonal: q_shoulder, q_elbow, q̇_shoulder, q̇_elbow
  model:                                # linearised instead of the MuJoCo task
    _target_: pireps_torch.tasks.TorchNativeRobotTask
    task: ${task}
algorithm:
  num_samples: 800
iterations: 60
eval_every: 10
eval_samples: 500
progress: false
