# Step-based PI-REPS whose fit pools each step's weighted samples with those of the
# neighbouring steps (beyond the paper, docs/beyond.md); no entropy bound. The option that
# meets the default task's bar. Keys are PIREPS's constructor arguments.
_target_: pireps_torch.algorithms.PIREPS
num_samples: 800          # N
kl_bound: 0.9             # ε
weighting: step           # step | episode
use_features: true        # false: the "No features" baseline (θ ≡ 0)
dual_solver: newton       # newton (batched, closed-form Hessian) | lbfgs (torch.optim.LBFGS per step)
dual_max_iterations: 200
dual_tolerance: 1.0e-08
dual_check_tolerance: 1.0e-06
entropy_loss_bound: null  # γ: H(N(0, Σ_t)) may fall by at most γ nats per update (null: off, the paper)
time_pooling: 2           # h: step t is fitted to steps t−h … t+h, triangular kernel (0: the paper)
