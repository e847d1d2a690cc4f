# Step-based PI-REPS (ALGORITHM.md §2). Keys are PIREPS's constructor arguments.
_target_: pireps_torch.algorithms.PIREPS
num_samples: 800          # N
kl_bound: 0.9             # ε
weighting: step           # step | episode
use_features: true        # false: the "No features" baseline (θ ≡ 0)
dual_solver: newton       # newton (batched, closed-form Hessian) | lbfgs (torch.optim.LBFGS per step)
dual_max_iterations: 200
dual_tolerance: 1.0e-08
dual_check_tolerance: 1.0e-06
