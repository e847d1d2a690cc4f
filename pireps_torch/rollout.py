"""Batched sampling of N trajectories under a policy (docs/algorithm.md §2 step 1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pireps_torch.gaussian import log_density
from pireps_torch.policies.base import Policy
from pireps_torch.tasks.base import Task
from pireps_torch.validation import check_count, check_generator, is_finite


def check_rollout_parts(
    task: object, policy: object, num_samples: object, generator: object
) -> int:
    """The arguments of `rollout`/`evaluate` fit together: a task and a policy (in that
    order), N an integer >= 1, a generator on the task's device, a policy of the task's
    horizon, dimensions, dtype and device. Once per call, attributes only. Returns N.

    Raises:
        TypeError, ValueError: naming the argument and what fits.
    """
    for name, part, members in (
        ("task", task, ("dynamics", "horizon", "noise_cov", "initial_state", "reward")),
        ("policy", policy, ("horizon", "state_dim", "action_dim", "mean", "sample", "log_prob")),
    ):
        absent = [m for m in members if not hasattr(part, m)]
        if absent:
            raise TypeError(
                f"{name} must be a {name.capitalize()} (rollout(task, policy, num_samples)); "
                f"{type(part).__name__} has no {', '.join(absent)}"
            )
    num_samples = check_count("num_samples", num_samples)
    noise_cov = task.noise_cov
    check_generator(generator, noise_cov.device)
    for name, want in (
        ("horizon", task.horizon),
        ("state_dim", task.state_dim),
        ("action_dim", task.action_dim),
    ):
        have = getattr(policy, name)
        if have != want:
            raise ValueError(
                f"policy.{name}={have!r} does not fit the task, whose {name} is {want}; build the "
                f"policy for the task, e.g. {type(policy).__name__}.for_task(task)"
            )
    kind = _tensor_kind(policy)
    if kind is not None and kind != (noise_cov.dtype, noise_cov.device):
        raise ValueError(
            f"the policy is {kind[0]} on {kind[1]} but the task is {noise_cov.dtype} on "
            f"{noise_cov.device}; build both with the same dtype and device (for_task(task) "
            f"takes the task's), or move the policy with policy.to({noise_cov.dtype}) / "
            f".to({str(noise_cov.device)!r})"
        )
    return num_samples


def _tensor_kind(policy: object) -> tuple[torch.dtype, torch.device] | None:
    """dtype and device of a policy's first floating tensor (an nn.Module's parameters and
    buffers; a ``cov``), or None for a policy that holds none."""
    cov = getattr(policy, "cov", None)
    if torch.is_tensor(cov) and cov.is_floating_point():
        return cov.dtype, cov.device
    if isinstance(policy, torch.nn.Module):
        for tensor in (*policy.parameters(), *policy.buffers()):
            if tensor.is_floating_point():
                return tensor.dtype, tensor.device
    return None


def _diagonal(matrix: torch.Tensor) -> torch.Tensor | None:
    """The diagonal of a diagonal matrix (m, m), or None if an entry off it is not zero."""
    diagonal = torch.diagonal(matrix)
    return diagonal if torch.equal(matrix, torch.diag(diagonal)) else None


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
        deterministic: run the mean policy (evaluation, docs/algorithm.md §5).
        control_noise: False runs the system without its control noise (ε ≡ 0; e.g. to draw
            the nominal movement); the densities are then those of ε = 0.

    Raises:
        RolloutDiverged: if a state becomes NaN or Inf (names the first such step).
        TypeError, ValueError: arguments that do not fit (`check_rollout_parts`): N not an
            integer >= 1, a policy of another horizon, dimension, dtype or device than the
            task, a generator on another device.
    """
    num_samples = check_rollout_parts(task, policy, num_samples, generator)
    for name, flag in (("deterministic", deterministic), ("control_noise", control_noise)):
        if not isinstance(flag, bool):
            raise TypeError(f"{name} must be True or False, got {flag!r}")
    dynamics, horizon = task.dynamics, task.horizon
    noise_tril = torch.linalg.cholesky(task.noise_cov)
    x = task.initial_state(num_samples, generator)
    if x.shape != (num_samples, task.state_dim):
        raise ValueError(
            f"task.initial_state({num_samples}) must return shape (N, n) = "
            f"{(num_samples, task.state_dim)}, got {tuple(x.shape)}"
        )
    states = x.new_empty((horizon + 1, *x.shape))
    commands = x.new_empty((horizon, num_samples, task.action_dim))
    controls = torch.empty_like(commands)
    # The standard normals of all steps' control noise are drawn first (so the stream does
    # not depend on the policy) and scaled by L in place: a diagonal L (independent noise
    # per joint, as every task here has) in one op, a full one step by step. Nothing of size
    # (T, N, ·) is allocated beyond the outputs: at large N their first touch costs more
    # than the arithmetic.
    scale_each_step = False
    if control_noise:
        noise = torch.randn(commands.shape, generator=generator, dtype=x.dtype, device=x.device)
        diagonal = _diagonal(noise_tril)
        if diagonal is not None:
            noise.mul_(diagonal)  # the same values as noise @ Lᵀ: the other terms are +0
        else:
            scale_each_step = True
    else:
        noise = torch.zeros_like(commands)
    states[0] = x
    # The steps run in inference mode: each of their thousands of small ops skips autograd's
    # bookkeeping (no version counters, no views tracked): 1.2-1.3x the rollout at
    # N = 800 (docs/performance.md). What they compute is written into the outputs above,
    # which stay ordinary tensors; what the policy and the dynamics create here and keep is
    # an inference tensor (docs/custom_tasks.md).
    with torch.inference_mode():
        for t in range(horizon):
            u = policy.mean(t, x) if deterministic else policy.sample(t, x, generator)
            commands[t] = u
            if scale_each_step:
                noise[t] = noise[t] @ noise_tril.T
            torch.add(commands[t], noise[t], out=controls[t])
            applied = controls[t]
            if task.clip_command:  # the toolbox: saturate the command, then add the noise
                applied = task.saturate(u) + noise[t]
            x = dynamics.step(t, x, applied, generator)
            if t == 0 and x.shape != states.shape[1:]:  # a system of one's own: once
                raise ValueError(
                    "task.dynamics.step must return states of shape (N, n) = "
                    f"{tuple(states.shape[1:])}, got {tuple(x.shape)}"
                )
            states[t + 1] = x
    # One reduction finds out whether anything diverged (`is_finite`); only then is the
    # first bad step located.
    if not is_finite(states):
        finite = torch.isfinite(states).flatten(1).all(dim=-1)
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
