"""The `Dynamics` protocol: a batched, discrete-time map x_{t+1} = F_t(x_t, ũ_t).

docs/algorithm.md §1: ``ũ`` is the *total* control (policy command plus control noise);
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
        torque_limit: the symmetric clip of ũ that `step` applies, shape (m,), or None for
            a system that does not saturate (model learners fit on the clipped controls).
    """

    state_dim: int
    action_dim: int
    dt: float
    torque_limit: torch.Tensor | None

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
            generator: the only randomness of a stochastic system (`rollout` passes its
                own); a deterministic system ignores it.

        Returns:
            x_{t+1}, shape (..., n).
        """
        ...


@runtime_checkable
class HasAngles(Protocol):
    """A system whose first ``angle_dims`` state entries are angles (rad, defined mod 2π),
    e.g. the joint angles of `NLinkPendulum`; a model learner may encode them as (sin, cos).
    """

    angle_dims: int


@runtime_checkable
class HasJointPositions(Protocol):
    """A planar chain whose link ends can be drawn (the swing-up pictures)."""

    def joint_positions(self, q: torch.Tensor) -> torch.Tensor:
        """Base and link-end positions (x, z), q (..., n) → (..., n + 1, 2)."""
        ...


def clip_torque(u: torch.Tensor, limit: torch.Tensor | None) -> torch.Tensor:
    """sat(ũ) = clip(ũ, −limit, limit) per entry, the identity without a limit (docs/algorithm.md §1).

    Shapes: u (..., m), limit (m,) or None → (..., m).
    """
    return u if limit is None else torch.maximum(torch.minimum(u, limit), -limit)
