"""The `Task` protocol: dynamics, initial states, rewards, noise and evaluation in one place."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch

from pireps_torch.describe import SelfDescribing
from pireps_torch.dynamics import Dynamics
from pireps_torch.dynamics.base import clip_torque
from pireps_torch.validation import (
    check_count,
    check_generator,
    check_tensor,
    resolve_dtype,  # noqa: F401 (re-exported: the tasks import it from here)
)

if TYPE_CHECKING:
    from pireps_torch.rollout import Trajectories


def control_noise_cov(noise_std: float, dt: float, action_dim: int, **kw) -> torch.Tensor:
    """Σ_ε = Σ_u / dt with Σ_u = σ_w² I (docs/algorithm.md §1), shape (m, m)."""
    return (noise_std**2 / dt) * torch.eye(action_dim, **kw)


@runtime_checkable
class Task(Protocol):
    """A finite-horizon path-integral control problem (docs/algorithm.md §1).

    Attributes:
        dynamics: the system x_{t+1} = F(x_t, ũ_t).
        horizon: T control steps; trajectories have states x_0 … x_T.
        temperature: λ.
        noise_cov: Σ_ε, covariance of the per-step control noise, shape (m, m).
        clip_command: if True the command u is saturated *before* the noise is added and the
            dynamics does not clip (the authors' toolbox); densities are then approximate.
        torque_limit: the symmetric command limit used when ``clip_command`` (else None;
            the dynamics' own ``torque_limit`` then clips the total control ũ).

    The library reads these attributes and calls these methods, nothing else; tasks
    from ``pireps_torch.tasks`` also state their constructor arguments
    (`pireps_torch.describe`), which a checkpoint records.
    """

    dynamics: Dynamics
    horizon: int
    temperature: float
    noise_cov: torch.Tensor
    clip_command: bool
    torque_limit: torch.Tensor | None

    @property
    def state_dim(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """x_0 ~ μ, shape (N, n)."""
        ...

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """r_t(x_t) for t = 0 … T, states (T+1, N, n) → (T+1, N)."""
        ...

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """Task-specific evaluation figures of a batch of rollouts (e.g. balance error)."""
        ...

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """A command as the system applies it: clipped to ±torque_limit where the task has
        one (`saturate_command`), (..., m) → (..., m).

        A policy's ``act`` returns the unsaturated command; run it on a robot of your own as
        ``task.saturate(policy.act(t, x))`` to apply the same limit as the simulation.
        """
        ...


@runtime_checkable
class HasBalanceError(Protocol):
    """A task with a per-rollout balance error (the swing-up's, for the pictures' titles)."""

    def balance_rms(self, states: torch.Tensor) -> torch.Tensor:
        """RMS of the joint angles over the rewarded states, (T+1, N, n) → (N,)."""
        ...


def saturate_command(task: Task, u: torch.Tensor) -> torch.Tensor:
    """``u`` clipped to the limit the task applies: ``task.torque_limit`` when
    ``clip_command``, else the dynamics' ``torque_limit`` (None: unchanged); (..., m) → (..., m).
    """
    limit = task.torque_limit if task.clip_command else task.dynamics.torque_limit
    return clip_torque(u, limit)


def check_initial_state_call(task: Task, num_samples: object, generator: object) -> int:
    """The arguments of ``task.initial_state``: N an integer >= 1, a generator on the task's
    device (or None); returns N."""
    num_samples = check_count("num_samples", num_samples)
    check_generator(generator, task.noise_cov.device)
    return num_samples


def check_states(task: Task, states: object, name: str = "states") -> torch.Tensor:
    """``states`` of ``task``: (T+1, N, n) on the task's dtype and device (the rewards are
    per step, so a batch of another length or rank would be rewarded at the wrong steps)."""
    kw = task.noise_cov
    check_tensor(
        name,
        states,
        last=task.state_dim,
        dtype=kw.dtype,
        device=kw.device,
        min_ndim=3,
        owner="the task",
    )
    if states.ndim != 3 or states.shape[0] != task.horizon + 1:
        raise ValueError(
            f"{name} must have shape (T+1={task.horizon + 1}, N, n={task.state_dim}) (x_0 … x_T of "
            f"N rollouts), got {tuple(states.shape)}"
        )
    return states


class TaskDefaults(SelfDescribing):
    """The `Task` members most tasks share, for a task of your own to inherit: no command
    clip before the noise (the dynamics saturates ũ, if at all), `saturate` by the
    dynamics' limit, ``state_dim``/``action_dim`` those of the dynamics, and the
    constructor arguments recorded (`SelfDescribing`). Define ``dynamics``, ``horizon``,
    ``temperature``, ``noise_cov``, ``initial_state``, ``reward`` and ``metrics``.
    """

    dynamics: Dynamics
    clip_command: bool = False
    torque_limit: torch.Tensor | None = None

    @property
    def state_dim(self) -> int:
        return self.dynamics.state_dim

    @property
    def action_dim(self) -> int:
        return self.dynamics.action_dim

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """The command as the system applies it (`saturate_command`), (..., m) → (..., m)."""
        return saturate_command(self, u)
