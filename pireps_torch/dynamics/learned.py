"""Learned time-varying linear-Gaussian models of a system (docs/algorithm.md §4).

One model per time step, x_{t+1} ~ N(A_t x_t + B_t ũ_t + a_t, Σ_t), fitted by ridge-regularised
maximum likelihood on real transitions, batched over t. The fit is the conditional of a
weighted joint Gaussian over z = (x_t, ũ_t, x_{t+1}):

    μ_t, S_t = weighted mean and covariance of z at step t
    [A_t B_t] = S_yz (S_zz + ρ diag S_zz)⁻¹,  a_t = μ_y − [A_t B_t] μ_z,
    Σ_t = weighted residual covariance of the fitted map,

with y = x_{t+1}, z = (x_t, ũ_t). The weights let the fit borrow strength from neighbouring
time steps (a Gaussian kernel over |s − t|) and forget old data (a weight per trajectory, e.g.
γ^age of the iteration that collected it). With one-hot time weights, equal trajectory weights
and ρ = 0 it is the plain per-step least-squares / ML fit.

`LearnedLinearDynamics` is a `Dynamics`: `pireps_torch.rollout.rollout` samples virtual
trajectories from it like from any other system. `ModelDynamics` is what it shares with the
other learned model, `pireps_torch.dynamics.ensemble.EnsembleDynamics` (saturation of ũ and
clipping to the data's region around the model's own step).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pireps_torch.dynamics.base import clip_torque
from pireps_torch.dynamics.linear import LinearGaussianDynamics


@dataclass(frozen=True)
class LinearModels:
    """Fitted per-step models x_{t+1} ~ N(A_t x + B_t ũ + a_t, Σ_t).

    Attributes:
        A: (T, n, n). B: (T, n, m). offset: a_t, (T, n). noise_cov: Σ_t, (T, n, n).
        effective_samples: the weighted number of transitions behind each step's fit, (T,).
    """

    A: torch.Tensor
    B: torch.Tensor
    offset: torch.Tensor
    noise_cov: torch.Tensor
    effective_samples: torch.Tensor

    def predict(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """The mean next states A_t x_t + B_t ũ_t + a_t.

        Shapes: states (T, N, n) (x_0 … x_{T−1}), controls (T, N, m) → (T, N, n).
        """
        return states @ self.A.mT + controls @ self.B.mT + self.offset[:, None, :]

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Plain tensors only (checkpointable with ``weights_only=True``)."""
        return {name: getattr(self, name) for name in _LINEAR_FIELDS}

    @classmethod
    def from_state_dict(cls, plain: dict[str, torch.Tensor]) -> LinearModels:
        missing = [k for k in _LINEAR_FIELDS if k not in plain]
        if missing:
            raise ValueError(
                f"a LinearModels state needs the entries {missing}, it has {sorted(plain)}"
            )
        return cls(**{k: plain[k] for k in _LINEAR_FIELDS})


_LINEAR_FIELDS = ("A", "B", "offset", "noise_cov", "effective_samples")


def time_kernel(
    horizon: int, bandwidth: float, *, dtype: torch.dtype, device: torch.device | str
) -> torch.Tensor:
    """K[t, s] = exp(−½ ((t − s)/bandwidth)²), 1 on the diagonal; bandwidth 0: the identity.

    Shape (T, T): row t weighs the transitions of step s in the fit of step t.
    """
    if bandwidth == 0:
        return torch.eye(horizon, dtype=dtype, device=device)
    steps = torch.arange(horizon, dtype=dtype, device=device)
    return torch.exp(-0.5 * ((steps[:, None] - steps[None, :]) / bandwidth) ** 2)


def fit_linear_models(
    states: torch.Tensor,
    controls: torch.Tensor,
    *,
    sample_weights: torch.Tensor | None = None,
    time_bandwidth: float = 0.0,
    ridge: float = 1e-6,
    min_noise: float = 1e-8,
) -> LinearModels:
    """Weighted ridge ML fit of one linear-Gaussian model per step (module docstring).

    Args:
        states: x_0 … x_T of M real trajectories, shape (T+1, M, n).
        controls: the total controls ũ_t that acted, shape (T, M, m).
        sample_weights: a non-negative weight per trajectory (forgetting), shape (M,);
            None weighs all alike.
        time_bandwidth: std (in steps) of the Gaussian kernel over neighbouring steps; 0 fits
            every step on its own transitions only.
        ridge: ρ, relative to each input's own variance (scale-free); the intercept is free.
        min_noise: eigenvalue floor of Σ_t, so that it stays a covariance.

    Returns:
        `LinearModels` with T steps.
    """
    horizon, num, n = states.shape[0] - 1, states.shape[1], states.shape[2]
    if controls.shape[:2] != (horizon, num):
        raise ValueError(
            f"controls must have shape (T={horizon}, M={num}, m), got {tuple(controls.shape)}"
        )
    if num < 1:
        raise ValueError("fit_linear_models needs at least one trajectory")
    dtype, device = states.dtype, states.device
    weights = (
        torch.ones(num, dtype=dtype, device=device)
        if sample_weights is None
        else sample_weights.to(dtype)
    )
    data = torch.cat([states[:-1], controls, states[1:]], dim=-1)  # z = (x, ũ, x'), (T, M, D)
    center = data.mean(dim=(0, 1))  # a global shift against cancellation in the raw moments
    data = data - center
    kernel = time_kernel(horizon, time_bandwidth, dtype=dtype, device=device)  # (T, T)
    # w[t, s, i] = K[t, s] w_i, summed over (s, i): raw moments of step t's weighted data
    mass = kernel.sum(-1) * weights.sum()  # (T,)
    first = kernel @ (weights @ data)  # (T, D)
    second = torch.einsum(
        "ts,sid,sie->tde", kernel, data * weights[None, :, None], data
    )  # (T, D, D)
    sum_sq = (kernel**2).sum(-1) * (weights**2).sum()
    mean = first / mass[:, None]
    cov = second / mass[:, None, None] - mean[:, :, None] * mean[:, None, :]
    cov = 0.5 * (cov + cov.mT)
    d_in = n + controls.shape[-1]
    s_zz, s_yz, s_yy = cov[:, :d_in, :d_in], cov[:, d_in:, :d_in], cov[:, d_in:, d_in:]
    diag = torch.diagonal(s_zz, dim1=-2, dim2=-1)  # (T, d_in)
    scale = diag.mean(-1, keepdim=True).clamp_min(1e-300)
    # Relative ridge per input; a tiny floor keeps constant inputs (e.g. a saturated ũ) solvable.
    regulariser = torch.diag_embed(ridge * diag + 1e-12 * scale)
    gain = torch.linalg.solve(s_zz + regulariser, s_yz.mT).mT  # [A B], (T, n, d_in)
    # The residual covariance of the fitted map on the weighted data (≥ 0 for any gain).
    residual_cov = s_yy - gain @ s_yz.mT - s_yz @ gain.mT + gain @ s_zz @ gain.mT
    residual_cov = 0.5 * (residual_cov + residual_cov.mT)
    evals, evecs = torch.linalg.eigh(residual_cov)
    residual_cov = (evecs * evals.clamp_min(min_noise)[..., None, :]) @ evecs.mT
    mean_z, mean_y = mean[:, :d_in] + center[:d_in], mean[:, d_in:] + center[d_in:]
    offset = mean_y - (gain @ mean_z[..., None])[..., 0]
    return LinearModels(
        A=gain[..., :n],
        B=gain[..., n:],
        offset=offset,
        noise_cov=residual_cov,
        effective_samples=mass**2 / sum_sq,
    )


class ModelDynamics:
    """What every learned model does around its own prediction, as a `Dynamics`.

    ``step`` clips ũ to the actuators' torque limit (the real system's known saturation,
    docs/algorithm.md §1), asks the subclass's ``_next`` for x_{t+1}, and clips that to the
    region the real data cover, if given.

    Args:
        state_dim, action_dim: n and m.
        noise_scale: s ≥ 0 of the model's process noise (what it scales is the subclass's).
        torque_limit: ũ is clipped to ±limit before the model; shape (m,) or None.
        generator: the process-noise stream when `step` is given none (`rollout` passes none).
        dt: seconds per step (recorded only).
        state_bounds: optional (low, high), each (T+1, n): x_{t+1} is clipped to
            [low[t+1], high[t+1]], the region the real data cover (where the model is valid).
    """

    def __init__(
        self,
        *,
        state_dim: int,
        action_dim: int,
        noise_scale: float,
        torque_limit: torch.Tensor | None,
        generator: torch.Generator | None,
        dt: float,
        state_bounds: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> None:
        if noise_scale < 0:
            raise ValueError(f"noise_scale must be >= 0, got {noise_scale!r}")
        self.state_dim, self.action_dim, self.dt = state_dim, action_dim, float(dt)
        self.noise_scale = float(noise_scale)
        self.torque_limit, self.state_bounds, self.generator = torque_limit, state_bounds, generator

    def _next(
        self, t: int, x: torch.Tensor, u: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        raise NotImplementedError

    def step(
        self, t: int, x: torch.Tensor, u: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """x_{t+1} for x (..., n) and total controls ũ (..., m); returns (..., n)."""
        u = clip_torque(u, self.torque_limit)
        x_next = self._next(t, x, u, generator if generator is not None else self.generator)
        if self.state_bounds is not None:
            low, high = self.state_bounds
            x_next = torch.maximum(torch.minimum(x_next, high[t + 1]), low[t + 1])
        return x_next


class LearnedLinearDynamics(ModelDynamics):
    """Fitted per-step models as a `Dynamics`: x_{t+1} = A_t x + B_t sat(ũ) + a_t + w_t.

    The virtual system of model-based PI-REPS. The process noise w_t ~ N(0, s² Σ_t) is the
    fit's residual covariance scaled by ``noise_scale`` (0: the mean model only).

    Args:
        models: the fit (`fit_linear_models`).
        noise_scale, torque_limit, generator, dt, state_bounds: as `ModelDynamics`.
    """

    def __init__(
        self,
        models: LinearModels,
        *,
        noise_scale: float = 1.0,
        torque_limit: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        dt: float = 1.0,
        state_bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        super().__init__(
            state_dim=models.A.shape[-1],
            action_dim=models.B.shape[-1],
            noise_scale=noise_scale,
            torque_limit=torque_limit,
            generator=generator,
            dt=dt,
            state_bounds=state_bounds,
        )
        self.models = models
        self.linear = LinearGaussianDynamics(
            A=models.A,
            B=models.B,
            offset=models.offset,
            noise_cov=noise_scale**2 * models.noise_cov if noise_scale > 0 else None,
            dt=dt,
            dtype=models.A.dtype,
            device=models.A.device,
        )
        self.horizon = models.A.shape[0]

    def _next(
        self, t: int, x: torch.Tensor, u: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        return self.linear.step(t, x, u, generator)
