"""Linear dynamics with quadratic state rewards: the exact check of docs/algorithm.md §6."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from pireps_torch.dynamics import LinearGaussianDynamics
from pireps_torch.gaussian import standard_normal
from pireps_torch.tasks.base import (
    TaskDefaults,
    check_initial_state_call,
    check_states,
    control_noise_cov,
    resolve_dtype,
)
from pireps_torch.validation import (
    ConfigError,
    check_device,
    check_non_negative,
    check_positive,
    check_positive_int,
)

if TYPE_CHECKING:
    from pireps_torch.rollout import Trajectories


class LinearQuadraticTask(TaskDefaults):
    """x_{t+1} = A x_t + B ũ_t with reward r_t(x) = −½ xᵀQx for t = 1 … T.

    With control cost R = λΣ_ε⁻¹ the optimal path distribution p* is Gaussian and its
    total-control conditional is known in closed form (`riccati`), so the policy PI-REPS
    converges to can be checked exactly.

    Args:
        A: (n, n) state matrix. B: (n, m) input matrix.
        state_cost: Q, (n, n) symmetric positive semi-definite.
        horizon: T.
        dt: control step (s), for Σ_ε = σ_w²/dt · I.
        noise_std: σ_w.
        temperature: λ.
        initial_mean, initial_std: x_0 ~ N(initial_mean, diag(initial_std²)).
        dtype, device: of every tensor of the task.
    """

    def __init__(
        self,
        *,
        A: Sequence[Sequence[float]] | torch.Tensor,
        B: Sequence[Sequence[float]] | torch.Tensor,
        state_cost: Sequence[Sequence[float]] | torch.Tensor,
        horizon: int,
        dt: float,
        noise_std: float,
        temperature: float = 1.0,
        initial_mean: Sequence[float] | torch.Tensor | None = None,
        initial_std: Sequence[float] | torch.Tensor | float = 0.0,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        check_positive_int("horizon", horizon)
        check_positive("dt", dt)
        check_positive("noise_std", noise_std)
        check_positive("temperature", temperature)
        kw = {"dtype": resolve_dtype(dtype), "device": check_device("device", device)}
        self.A = torch.as_tensor(A, **kw)
        self.B = torch.as_tensor(B, **kw)
        if self.A.ndim != 2 or self.A.shape[0] != self.A.shape[1] or self.A.shape[0] == 0:
            raise ConfigError(f"A must be a square (n, n) matrix, got shape {tuple(self.A.shape)}")
        n = self.A.shape[-1]
        if self.B.ndim != 2 or self.B.shape[0] != n or self.B.shape[1] == 0:
            raise ConfigError(
                f"B must have shape (n={n}, m) (n the size of A), got {tuple(self.B.shape)}"
            )
        for name, value in (("A", self.A), ("B", self.B)):
            if not bool(torch.isfinite(value).all()):
                raise ConfigError(f"{name} must be finite, got {value.tolist()}")
        self.state_cost = torch.as_tensor(state_cost, **kw)
        if self.state_cost.shape != (n, n):
            raise ValueError(
                f"state_cost must have shape ({n}, {n}), got {tuple(self.state_cost.shape)}"
            )
        self.dynamics = LinearGaussianDynamics(A=self.A, B=self.B, dt=dt, **kw)
        self.horizon, self.temperature = horizon, float(temperature)
        mean = torch.zeros(n, **kw) if initial_mean is None else torch.as_tensor(initial_mean, **kw)
        std = torch.as_tensor(initial_std, **kw).expand(n).clone()
        if mean.shape != (n,):
            raise ValueError(f"initial_mean must have shape ({n},), got {tuple(mean.shape)}")
        check_non_negative("initial_std", float(std.min()))
        self.initial_mean, self.initial_std = mean, std
        self.noise_cov = control_noise_cov(noise_std, dt, self.B.shape[-1], **kw)
        self.clip_command, self.torque_limit = False, None
        self._kw = kw

    @property
    def state_dim(self) -> int:
        return self.A.shape[-1]

    @property
    def action_dim(self) -> int:
        return self.B.shape[-1]

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """x_0 ~ N(initial_mean, diag(initial_std²)), shape (N, n)."""
        num_samples = check_initial_state_call(self, num_samples, generator)
        xi = standard_normal((num_samples, self.state_dim), generator=generator, **self._kw)
        return self.initial_mean + xi * self.initial_std

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """−½ x_tᵀ Q x_t for t ≥ 1 (0 at t = 0), (T+1, N, n) → (T+1, N)."""
        check_states(self, states)
        r = -0.5 * ((states @ self.state_cost) * states).sum(-1)
        r[0] = 0.0
        return r

    def riccati(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Gains and total-control covariances of p* (docs/algorithm.md §6).

        Finite-horizon LQR with control cost R = λΣ_ε⁻¹: P_T = Q, and for t = T−1 … 0,
        K_t = −(R + BᵀP_{t+1}B)⁻¹ BᵀP_{t+1}A, P_t = Q + AᵀP_{t+1}(A + BK_t).

        Returns:
            K (T, m, n) and the covariance λ(R + BᵀP_{t+1}B)⁻¹ = (Σ_ε⁻¹ + BᵀP_{t+1}B/λ)⁻¹,
            shape (T, m, m).
        """
        A, B, Q = self.A, self.B, self.state_cost
        R = self.temperature * torch.linalg.inv(self.noise_cov)
        P = Q.clone()
        gains, covs = [], []
        for _ in range(self.horizon):
            S = R + B.T @ P @ B
            K = -torch.linalg.solve(S, B.T @ P @ A)
            gains.append(K)
            covs.append(self.temperature * torch.linalg.inv(S))
            P = Q + A.T @ P @ (A + B @ K)
        return torch.stack(gains[::-1]), torch.stack(covs[::-1])

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """Mean final squared distance to the origin."""
        check_states(self, getattr(trajectories, "states", None), "trajectories.states")
        return {"final_state_sq": float((trajectories.states[-1] ** 2).sum(-1).mean())}


def double_integrator(
    *,
    dt: float = 0.1,
    horizon: int = 25,
    position_cost: float = 20.0,
    velocity_cost: float = 2.0,
    noise_std: float = 0.5,
    temperature: float = 1.0,
    initial_position: float = 1.0,
    initial_std: float = 0.2,
    dtype: torch.dtype | str = "float64",
    device: str | torch.device = "cpu",
) -> LinearQuadraticTask:
    """A 1-D double integrator (position, velocity) driven to the origin."""
    return LinearQuadraticTask(
        A=[[1.0, dt], [0.0, 1.0]],
        B=[[0.5 * dt * dt], [dt]],
        state_cost=[[position_cost, 0.0], [0.0, velocity_cost]],
        horizon=horizon,
        dt=dt,
        noise_std=noise_std,
        temperature=temperature,
        initial_mean=[initial_position, 0.0],
        initial_std=initial_std,
        dtype=dtype,
        device=device,
    )
