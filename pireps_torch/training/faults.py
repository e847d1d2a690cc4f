"""Numerical faults that stop a run, and the error that reports them (`TrainingFailed`)."""

from __future__ import annotations

import torch

from pireps_torch.distributed import PeerFailed
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import Trajectories
from pireps_torch.validation import is_finite

# What stops a run in the iteration it happens (RolloutDiverged is a FloatingPointError;
# PeerFailed: such a fault, or any error, in another process of a data-parallel run).
FAULTS = (FloatingPointError, torch.linalg.LinAlgError, PeerFailed)


class TrainingFailed(RuntimeError):
    """Training stopped on a numerical fault; the last good checkpoint is kept.

    Attributes:
        iteration: the iteration that failed.
        checkpoint_iteration: the iteration of the checkpoint on disk (None if none yet).
    """

    def __init__(self, message: str, *, iteration: int, checkpoint_iteration: int | None) -> None:
        super().__init__(message)
        self.iteration, self.checkpoint_iteration = iteration, checkpoint_iteration

    def __reduce__(self):  # picklable for process-based sweep launchers
        return (_training_failed, (str(self), self.iteration, self.checkpoint_iteration))


def explain_inference_tensor(err: RuntimeError) -> RuntimeError | None:
    """torch's refusal to use an inference tensor, with where this one came from; None for
    any other error. The rollout's steps run under ``torch.inference_mode()``, so a tensor
    that a policy's ``sample`` / ``mean`` or a dynamics' ``step`` makes there and keeps is
    one (docs/custom_tasks.md)."""
    text = str(err)
    if "nference tensor" not in text:
        return None
    return RuntimeError(
        f"{text.rstrip('. ')}. An inference tensor here is one that the policy's sample / "
        "mean or the dynamics' step made inside the rollout, which runs its steps under "
        "torch.inference_mode(), and kept for later: build what those methods keep under "
        "`with torch.inference_mode(False):`, or clone it before it is used outside the "
        "rollout (docs/custom_tasks.md)"
    )


def _training_failed(message: str, iteration: int, checkpoint: int | None) -> TrainingFailed:
    return TrainingFailed(message, iteration=iteration, checkpoint_iteration=checkpoint)


def check_finite_batch(traj: Trajectories) -> None:
    """Rewards and log-ratios of finite states can still overflow; the dual must not see them.

    Raises:
        FloatingPointError: naming the field, the first bad step and how many samples.
    """
    for name in ("rewards", "log_ratio", "controls"):
        values = getattr(traj, name)
        if not is_finite(values):
            finite = torch.isfinite(values).reshape(values.shape[0], values.shape[1], -1)
            bad = ~finite.all(-1)  # (T, N)
            step = int(bad.any(-1).nonzero()[0])
            raise FloatingPointError(
                f"the rollout's {name} are NaN/Inf first at step {step} "
                f"({int(bad[step].sum())} of {traj.num_samples} samples)"
            )


def check_finite_policy(policy: Policy) -> None:
    """Raises FloatingPointError naming every policy tensor with non-finite entries."""
    bad = {
        name: int((~torch.isfinite(value)).sum())
        for name, value in policy.state_dict().items()
        if torch.is_tensor(value) and value.is_floating_point() and not is_finite(value)
    }
    if bad:
        parts = ", ".join(f"{name}: {count} non-finite" for name, count in bad.items())
        raise FloatingPointError(f"the update left a non-finite policy ({parts})")
