# The paper's model class for model-based PI-REPS: one linear-Gaussian model per time step,
# x_{t+1} ~ N(A_t x_t + B_t ũ_t + a_t, Σ_t), weighted ridge ML. Keys are LinearModelLearner's
# constructor arguments.
_target_: pireps_torch.algorithms.models.LinearModelLearner
ridge: 1.0e-06            # relative ridge of the fit
time_bandwidth: 0.0       # kernel std (steps) over neighbouring steps; 0: per step only
forgetting: 1.0           # weight γ^age of a batch collected age iterations ago
noise_scale: 1.0          # virtual process noise = this × the fit's residual std (0: the mean model)
