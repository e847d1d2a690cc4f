"""Batched sampling of N trajectories under a policy (ALGORITHM.md §2 step 1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pireps_torch.gaussian import log_density, standard_normal
from pireps_torch.policies.base import Policy
from pireps_torch.tasks.base import Task


class RolloutDiverged(FloatingPointError):
    """A rollout produced NaN or Inf states."""


@dataclass(frozen=True)
class Trajectories:
    """N sampled trajectories, time-major.

    Attributes:
        states: x_0 … x_T, shape (T+1, N, n).
        commands: u_t, what the policy commanded, shape (T, N, m).
        noise: ε_t, the control noise, shape (T, N, m).
        controls: ũ_t = u_t + ε_t, the total control the densities are of, shape (T, N, m).
        rewards: r_t(x_t) for t = 0 … T, shape (T+1, N).
        log_ratio: log π̃_t(ũ_t|x_t) − log p_uc(ũ_t), shape (T, N).
    """

    states: torch.Tensor
    commands: torch.Tensor
    noise: torch.Tensor
    controls: torch.Tensor
    rewards: torch.Tensor
    log_ratio: torch.Tensor

    @property
    def num_samples(self) -> int:
        return self.states.shape[1]

    @property
    def horizon(self) -> int:
        return self.commands.shape[0]

    def returns(self) -> torch.Tensor:
        """Σ_t r_t(x_t) per trajectory, shape (N,)."""
        return self.rewards.sum(dim=0)

    def pi_objective(self, temperature: float) -> torch.Tensor:
        """Σ_t r_t − λ Σ_t log π̃_t/p_uc per trajectory (its mean estimates J(π), §1), (N,)."""
        return self.returns() - temperature * self.log_ratio.sum(dim=0)


@torch.no_grad()
def rollout(
    task: Task,
    policy: Policy,
    num_samples: int,
    *,
    generator: torch.Generator | None = None,
    deterministic: bool = False,
    control_noise: bool = True,
) -> Trajectories:
    """Sample N trajectories of ``task`` under ``policy``, all in one batch.

    Args:
        task: the problem (dynamics, x_0 distribution, reward, Σ_ε).
        policy: commands u_t; with ``deterministic`` its mean μ_t(x) without exploration.
        num_samples: N.
        generator: the only source of randomness (x_0, exploration, control noise, and the
            process noise of a stochastic dynamics, whose ``step`` it is passed to).
        deterministic: run the mean policy (evaluation, ALGORITHM.md §5).
        control_noise: False runs the system without its control noise (ε ≡ 0; e.g. to draw
            the nominal movement); the densities are then those of ε = 0.

    Raises:
        RolloutDiverged: if a state becomes NaN or Inf (names the first such step).
    """
    dynamics, horizon = task.dynamics, task.horizon
    noise_tril = torch.linalg.cholesky(task.noise_cov)
    x = task.initial_state(num_samples, generator)
    states = x.new_empty((horizon + 1, *x.shape))
    commands = x.new_empty((horizon, num_samples, task.action_dim))
    controls = torch.empty_like(commands)
    # The standard normals of all steps' control noise are drawn first (so the stream does
    # not depend on the policy); each step scales its own slice by L in place. Nothing of
    # size (T, N, ·) is allocated beyond the outputs: at large N their first touch costs
    # more than the arithmetic.
    if control_noise:
        noise = standard_normal(commands.shape, generator=generator, dtype=x.dtype, device=x.device)
    else:
        noise = torch.zeros_like(commands)
    states[0] = x
    for t in range(horizon):
        u = policy.mean(t, x) if deterministic else policy.sample(t, x, generator)
        commands[t] = u
        if control_noise:
            noise[t] = noise[t] @ noise_tril.T
        torch.add(commands[t], noise[t], out=controls[t])
        applied = controls[t]
        if task.clip_command:  # the toolbox: saturate the command, then add the noise
            applied = task.saturate(u) + noise[t]
        x = dynamics.step(t, x, applied, generator)
        states[t + 1] = x
    # One reduction finds out whether anything diverged (a NaN or Inf anywhere makes the
    # sum non-finite); only then is the first bad step located.
    if not bool(torch.isfinite(states.sum())):
        finite = torch.isfinite(states).flatten(1).all(dim=-1)
        if not finite.all():
            first = int((~finite).nonzero()[0])
            raise RolloutDiverged(
                f"rollout produced NaN/Inf states first at step {first} of {horizon} "
                f"({int((~torch.isfinite(states[first])).any(-1).sum())} of {num_samples} samples)"
            )
    log_uc = log_density(controls, noise_tril)
    if deterministic:  # π̃ = N(μ, Σ_ε): the total control minus the mean is the noise
        log_pi = log_density(noise, noise_tril)
    else:
        log_pi = policy.log_prob(states[:-1], controls, task.noise_cov)
    log_ratio = torch.sub(log_pi, log_uc, out=log_uc)  # in place: log_uc is this function's own
    return Trajectories(states, commands, noise, controls, task.reward(states), log_ratio)
