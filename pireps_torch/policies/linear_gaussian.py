"""Time-varying linear-Gaussian policy π_t(u|x) = N(k_t + K_t x, Σ_t) (docs/algorithm.md §2 step 5)."""

from __future__ import annotations

import torch

from pireps_torch.distributed import LOCAL, SampleGroup
from pireps_torch.distributed import weighted_least_squares as reduced_least_squares
from pireps_torch.gaussian import log_density, weighted_least_squares, weighted_scatter
from pireps_torch.policies.gaussian import GaussianPolicy
from pireps_torch.validation import check_non_negative


class LinearGaussianPolicy(GaussianPolicy):
    """A time-varying linear feedback law with Gaussian exploration.

    The total control that acts on the system is ũ = u + ε, so its density is
    π̃_t(ũ|x) = N(ũ; k_t + K_t x, Σ_t + Σ_ε).

    Args:
        horizon: T, number of control steps.
        state_dim: n.
        action_dim: m.
        init_std: initial exploration std per action dimension (Σ_0 = init_std² I).
        min_std: floor of the exploration std after each fit (eigenvalue floor of Σ_t).
        ridge: relative ridge of the weighted least-squares fit of the gains.
        feedback: if False, K_t ≡ 0 (open-loop controls, as in iterative PI control).
        dtype, device: of the parameters.

    Buffers:
        offset k (T, m), gain K (T, m, n), covariance Σ (T, m, m).
    """

    def __init__(
        self,
        *,
        horizon: int,
        state_dim: int,
        action_dim: int,
        init_std: float = 1.0,
        min_std: float = 1e-3,
        ridge: float = 1e-8,
        feedback: bool = True,
        dtype: torch.dtype | str = torch.float64,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(
            horizon=horizon,
            state_dim=state_dim,
            action_dim=action_dim,
            init_std=init_std,
            min_std=min_std,
            dtype=dtype,
            device=device,
        )
        check_non_negative("ridge", ridge)
        self.ridge, self.feedback = float(ridge), bool(feedback)
        self.register_buffer("offset", torch.zeros(horizon, action_dim, **self._kw))
        self.register_buffer("gain", torch.zeros(horizon, action_dim, state_dim, **self._kw))

    @torch.no_grad()
    def initialise(self, *, offset: torch.Tensor, gain: torch.Tensor) -> None:
        """Set the mean law k_t + K_t x (e.g. from `pireps_torch.algorithms.ilqr`); Σ_t stays.

        Shapes:
            offset (T, m), gain (T, m, n); finite. A policy with ``feedback=False`` accepts
            only K ≡ 0.
        """
        for name, value, shape in (
            ("offset", offset, tuple(self.offset.shape)),
            ("gain", gain, tuple(self.gain.shape)),
        ):
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != shape:
                got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value)
                raise ValueError(f"{name} must be a tensor of shape {shape}, got {got}")
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} must be finite")
        if not self.feedback and bool(gain.ne(0).any()):
            raise ValueError("gain must be zero for a policy with feedback=False")
        self.offset.copy_(offset)
        self.gain.copy_(gain)

    def mean(self, t: int, x: torch.Tensor) -> torch.Tensor:
        """k_t + K_t x, shape (..., m) for x of shape (..., n)."""
        t = self._check_step_input(t, x)
        if x.ndim == 2:  # one op, the same numbers as offset + x @ Kᵀ
            return torch.addmm(self.offset[t], x, self.gain[t].T)
        return self.offset[t] + x @ self.gain[t].T

    def means(self, x: torch.Tensor) -> torch.Tensor:
        """μ_t(x_t) for all steps, x (T, ..., n) → (T, ..., m)."""
        self._check_all_steps(x)
        shape = x.shape
        flat = x.reshape(shape[0], -1, shape[-1])
        mu = self.offset[:, None, :] + flat @ self.gain.transpose(-1, -2)
        return mu.reshape((*shape[:-1], self.action_dim))

    def log_prob(
        self, x: torch.Tensor, u_total: torch.Tensor, noise_cov: torch.Tensor
    ) -> torch.Tensor:
        """log N(ũ_t; k_t + K_t x_t, Σ_t + Σ_ε), x (T, ..., n), ũ (T, ..., m) → (T, ...)."""
        self._check_all_steps(x, u_total, noise_cov)
        scale_tril = torch.linalg.cholesky(self.cov + noise_cov)
        shape = x.shape
        flat_x, flat_u = (
            x.reshape(shape[0], -1, shape[-1]),
            u_total.reshape(shape[0], -1, self.action_dim),
        )
        # ũ − (k_t + K_t x) in one batched multiply-add over t
        residual = (flat_u - self.offset[:, None, :]).baddbmm_(flat_x, self.gain.mT, alpha=-1.0)
        return log_density(residual.reshape(u_total.shape), scale_tril)

    @torch.no_grad()
    def fit(
        self,
        x: torch.Tensor,
        u_total: torch.Tensor,
        weights: torch.Tensor,
        noise_cov: torch.Tensor,
        *,
        group: SampleGroup = LOCAL,
    ) -> dict[str, float]:
        """Weighted ML: least squares of ũ_t on [1, x_t], then Σ_t = Cov_w − Σ_ε, floored.

        Args:
            x: (T, N, n). u_total: (T, N, m). weights: (T, N), rows sum to 1. noise_cov: (m, m).
            group: the processes sharing the samples; the Gram matrices and weighted
                moments are all-reduced (`pireps_torch.distributed.weighted_least_squares`).
        """
        x, u_total, w = self._check_fit_input(x, u_total, weights, noise_cov, group)
        noise_cov = noise_cov.to(self.cov.dtype)
        if self.feedback:
            if group.size == 1:
                coef, total_cov = weighted_least_squares(x, u_total, w, self.ridge)
            else:
                coef, total_cov = reduced_least_squares(x, u_total, w, self.ridge, group=group)
            self.offset.copy_(coef[..., 0])
            self.gain.copy_(coef[..., 1:])
        else:
            mean = (w[..., None] * u_total).sum(dim=1)  # (T, m)
            if group.size > 1:
                mean = group.sum(mean)
            residual = u_total - mean[:, None, :]
            total_cov = weighted_scatter(residual, w)
            if group.size > 1:
                total_cov = group.sum(total_cov)
            self.offset.copy_(mean)
        self.fit_exploration(total_cov, noise_cov)
        return {"exploration_std": float(self.exploration_std.mean())}
