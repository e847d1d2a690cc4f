"""Evaluation of the mean policy under control noise (docs/algorithm.md §5)."""

from __future__ import annotations

import torch

from pireps_torch.policies.base import Policy
from pireps_torch.rollout import rollout
from pireps_torch.tasks.base import Task


def evaluate(
    task: Task, policy: Policy, num_samples: int, *, generator: torch.Generator | None = None
) -> dict[str, float]:
    """Fresh rollouts of the mean policy u = μ_t(x) (no exploration), under the control noise.

    Returns:
        ``return`` (mean Σ_t r_t), ``pi_objective`` (mean Σ_t r_t − λ log π̃/p_uc, i.e. the
        reward minus the quadratic control cost), and the task's own figures
        (for the swing-up: ``balance_error`` and ``success_rate``).
    """
    traj = rollout(task, policy, num_samples, generator=generator, deterministic=True)
    return {
        "return": float(traj.returns().mean()),
        "pi_objective": float(traj.pi_objective(task.temperature).mean()),
        **task.metrics(traj),
    }
