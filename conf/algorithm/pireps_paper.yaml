# Step-based PI-REPS (docs/algorithm.md §2). Keys are PIREPS's constructor arguments.
_target_: pireps_torch.algorithms.PIREPS
num_samples: 800          # N
kl_bound: 0.9             # ε
weighting: step           # step | episode
use_features: true        # false: the "No features" baseline (θ ≡ 0)
dual_solver: newton       # newton (batched, closed-form Hessian) | lbfgs (torch.optim.LBFGS per step)
dual_max_iterations: 200
dual_tolerance: 1.0e-08
dual_check_tolerance: 1.0e-06
entropy_loss_bound: null  # γ: H(N(0, Σ_t)) may fall by at most γ nats per update (null: off, the paper; docs/beyond.md)
time_pooling: 0           # h > 0: step t is fitted to steps t−h … t+h, triangular kernel (0: the paper; docs/beyond.md)
pool_covariance: true     # with time_pooling: pool the exploration covariance too (false: each step's own)
