# Per step a mixture of K linear-Gaussian experts with Gaussian gates in x (a joint Gaussian
# mixture over (x, ũ) conditioned on x), fitted by weighted EM (pireps_torch.policies.mixture).
# horizon, state_dim and action_dim come from the task.
_target_: pireps_torch.policies.MixturePolicy
num_components: 2          # K
init_std: 1.0              # initial exploration std (N·m) of every expert
min_std: 0.001             # floor of each expert's exploration std after each fit
em_iterations: 20          # EM iterations per fit
ridge: 1.0e-06             # relative ridge of the gains and of the gates' state covariances
min_component_weight: 0.001  # a lighter component is re-seeded by splitting the heaviest
deterministic_action: mean   # mean: gate-weighted mean (smooth; balances better) | expert: most probable expert
warm_start: true           # EM starts from the previous fit (false: k-means++ every fit)
seed: ${seed}              # the k-means++ initialisation
dtype: ${dtype}
device: ${device}
