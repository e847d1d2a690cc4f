# Time-varying linear-Gaussian policy N(k_t + K_t x, Σ_t). horizon, state_dim and action_dim
# come from the task.
_target_: pireps_torch.policies.LinearGaussianPolicy
init_std: 1.0             # initial exploration std (N·m)
min_std: 0.001            # floor of the exploration std after each fit
ridge: 1.0e-08            # relative ridge of the gain fit
feedback: true            # false: open loop (K_t ≡ 0)
dtype: ${dtype}
device: ${device}
