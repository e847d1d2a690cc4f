"""The `Dynamics` protocol: a batched, discrete-time map x_{t+1} = F_t(x_t, ũ_t).

ALGORITHM.md §1: ``ũ`` is the *total* control (policy command plus control noise);
torque saturation, if any, is part of ``F``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


@runtime_checkable
class Dynamics(Protocol):
    """A batched discrete-time system.

    Attributes:
        state_dim: n, the size of x.
        action_dim: m, the size of ũ.
        dt: seconds per control step.
    """

    state_dim: int
    action_dim: int
    dt: float

    def step(
        self,
        t: int,
        x: torch.Tensor,
        u: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Advance one control step.

        Args:
            t: the control step index (time-varying systems use it).
            x: states, shape (..., n).
            u: total controls ũ held over the step, shape (..., m).
            generator: randomness for stochastic systems.

        Returns:
            x_{t+1}, shape (..., n).
        """
        ...


def clip_torque(u: torch.Tensor, limit: torch.Tensor | None) -> torch.Tensor:
    """sat(ũ) = clip(ũ, −limit, limit) per entry, the identity without a limit (ALGORITHM.md §1).

    Shapes: u (..., m), limit (m,) or None → (..., m).
    """
    return u if limit is None else torch.maximum(torch.minimum(u, limit), -limit)
