# Time-varying linear-Gaussian policy N(k_t + K_t x, Σ_t) whose k_t, K_t start as the iLQR
# feedback law of the task's own model and reward (pireps_torch/algorithms/ilqr.py:
# deterministic cost −Σ r_t + Σ ½ uᵀRu with R = λΣ_ε⁻¹, docs/algorithm.md §1; commands kept
# inside the torque limits). horizon, state_dim and action_dim come from the task.
defaults:
  - linear_gaussian
  - _self_
_target_: pireps_torch.algorithms.ilqr.ilqr_policy
task: ${task}             # the task whose model and reward iLQR differentiates
model: null               # a differentiable stand-in of the task to solve on instead (null: the task)
initial_trajectory: null  # a file with a nominal {states, controls} to start iLQR from (null: zero controls)
solver:
  _target_: pireps_torch.algorithms.ilqr.ILQR
  iterations: 100         # the most backward passes
  tolerance: 1.0e-07      # stop below this relative cost decrease
  regularisation: 1.0e-06 # initial μ on Q_uu's diagonal (× R's mean diagonal)
  max_regularisation: 1.0e+08
  line_search: 12         # step sizes 1, ½, … tried at once (the best is taken)
  initial_samples: 4096   # x̄_0: the mean of this many draws of the task's x_0
  seed: 0                 # of those draws
  reward_lead: 0          # score x_t by the task's reward of step t + lead (0: the task's own cost)
