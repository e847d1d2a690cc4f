"""The `Policy` protocol shared by every policy family.

A policy is time-indexed: one object covers t = 0 … T−1. It commands u_t ~ π_t(·|x_t); the
system adds the control noise ε_t ~ N(0, Σ_ε), so what acts is ũ_t = u_t + ε_t and every
density the algorithms need is that of the *total* control, π̃_t(ũ|x) (ALGORITHM.md §1).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch


@runtime_checkable
class Policy(Protocol):
    """What the rollout, the algorithms and users need of a policy.

    Attributes:
        horizon: T, the number of control steps the policy covers.
        state_dim: n.
        action_dim: m.
    """

    horizon: int
    state_dim: int
    action_dim: int

    def mean(self, t: int, x: torch.Tensor) -> torch.Tensor:
        """The mean command μ_t(x), shape (..., m) for x of shape (..., n)."""
        ...

    def act(self, t: int, x: torch.Tensor) -> torch.Tensor:
        """The controller a user runs: the mean command, without exploration. (..., m)."""
        ...

    def sample(
        self, t: int, x: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """A command u_t ~ π_t(·|x) with exploration (no control noise), (..., m)."""
        ...

    def log_prob(
        self, x: torch.Tensor, u_total: torch.Tensor, noise_cov: torch.Tensor
    ) -> torch.Tensor:
        """log π̃_t(ũ_t|x_t) of the total control, for all steps at once.

        Args:
            x: states, shape (T, ..., n).
            u_total: total controls ũ, shape (T, ..., m).
            noise_cov: Σ_ε, shape (m, m).

        Returns:
            shape (T, ...).
        """
        ...

    def fit(
        self,
        x: torch.Tensor,
        u_total: torch.Tensor,
        weights: torch.Tensor,
        noise_cov: torch.Tensor,
    ) -> dict[str, float]:
        """Weighted maximum likelihood (ALGORITHM.md §2 step 5), in place.

        Maximises Σ_i w_ti log π̃_t(ũ_ti|x_ti) for every t, for the density of the total
        control, so the policy's own exploration excludes the noise the system adds.

        Args:
            x: states, shape (T, N, n).
            u_total: total controls ũ, shape (T, N, m).
            weights: normalised weights, shape (T, N), each row sums to 1.
            noise_cov: Σ_ε, shape (m, m).

        Returns:
            Scalar diagnostics, e.g. {"exploration_std": …}.
        """
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state_dict: dict[str, Any], strict: bool = True) -> Any: ...
