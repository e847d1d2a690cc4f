# Gaussian policy N(μ_θ(x, t), Σ_t) whose mean is one MLP of the state and a Fourier time
# encoding, shared by all steps; Adam on the weighted NLL, warm-started (pireps_torch.policies.mlp).
# horizon, state_dim and action_dim come from the task.
_target_: pireps_torch.policies.MLPPolicy
hidden_sizes: [32, 32]     # widths of the hidden layers (64: no better, 2.5x slower fit)
activation: tanh           # tanh | relu | elu | silu
time_features: 8           # Fourier frequencies of τ = t/(T−1)
exploration: per_step      # per_step: Σ_t per step | shared: one Σ for all steps
init_std: 1.0              # initial exploration std (N·m); the initial mean is 0
min_std: 0.001             # floor of the exploration std after each fit
epochs: 5                  # Adam passes over the T·N pairs per fit (upper bound with early stopping)
batch_size: 4096           # minibatch; 0 = full batch (integer weights then equal repetition exactly)
learning_rate: 0.003
weight_decay: 0.0
validation_fraction: 0.0   # > 0: hold out this share of the pairs and stop early on it
patience: 2                # epochs without held-out improvement before stopping
seed: ${seed}              # initial weights, minibatches, held-out splits
dtype: ${dtype}
device: ${device}
