"""The running mean of the policy over the last iterations (Polyak–Ruppert averaging).

Beyond the paper (docs/quad_link.md). Near convergence each PI-REPS update refits the policy
from N fresh samples, so the iterates scatter around their limit with the noise of a
weighted fit from N samples. Their running mean over K iterations has about 1/K of that
scatter: with ``average_from`` set, the `Trainer` keeps it from that iteration on,
evaluates it, and stores it in the checkpoint beside the iterate, and `load_policy`
returns it; the rollouts are still drawn from the current iterate. The same averaging of
parameters and buffers as ``torch.optim.swa_utils.AveragedModel(use_buffers=True)``, kept as
plain tensors so that the checkpoint stays loadable with ``weights_only=True``.
"""

from __future__ import annotations

import copy
from typing import Any

import torch

from pireps_torch.checkpoint import AVERAGE_KEY, CheckpointError, check_policy_state
from pireps_torch.policies.base import Policy
from pireps_torch.validation import ConfigError, check_positive_int


def check_average_from(average_from: int | None, iterations: int) -> None:
    """``average_from``: None, or an iteration from 1 to ``iterations``.

    Raises:
        ConfigError: naming the value.
    """
    if average_from is None:
        return
    check_positive_int("average_from", average_from)
    if average_from > iterations:
        raise ConfigError(
            f"average_from={average_from} is past iterations={iterations}: the run would "
            "never average (null turns averaging off)"
        )


class PolicyAverage:
    """The mean of a policy's state after each update from iteration ``start`` on.

    Floating-point entries (parameters and buffers) are averaged, others take the latest
    iterate's value. The mean of covariances is a covariance, so every built-in policy's
    mean is a valid policy of its class.

    Args:
        policy: the policy being trained; the mean is a copy of it.
        start: the first iteration (1-based) whose updated policy enters the mean.
    """

    def __init__(self, policy: Policy, *, start: int) -> None:
        check_positive_int("average_from", start)
        self.start = start
        self.policy = copy.deepcopy(policy)
        self.count = 0

    def update(self, policy: Policy, iteration: int) -> None:
        """Add ``policy``'s state after ``iteration``'s update (from ``start`` on)."""
        if iteration < self.start:
            return
        self.count += 1
        mine, theirs = self.policy.state_dict(), policy.state_dict()
        with torch.no_grad():
            for name, mean in mine.items():
                value = theirs[name]
                if self.count == 1 or not mean.is_floating_point():
                    mean.copy_(value)
                else:
                    mean.add_((value - mean) / self.count)

    def current(self, policy: Policy) -> Policy:
        """The mean once it holds an iterate, else ``policy`` itself."""
        return self.policy if self.count else policy

    def to_plain(self) -> dict[str, Any]:
        """The checkpoint's entry (`pireps_torch.checkpoint.AVERAGE_KEY`)."""
        return {"count": self.count, "state": self.policy.state_dict()}

    def restore(self, plain: Any, *, path: Any, iteration: int) -> None:
        """Take the mean back from a checkpoint of ``iteration`` (its entry, or None).

        Raises:
            CheckpointError: the entry is malformed, or its count does not fit ``iteration``
                and ``start`` (a checkpoint written with another ``average_from``).
        """
        expected = max(0, iteration - self.start + 1)
        where = f"checkpoint {path}: {AVERAGE_KEY}"
        if plain is None:
            if expected:
                raise CheckpointError(
                    f"checkpoint {path} is at iteration {iteration} but holds no policy "
                    f"average, which average_from={self.start} would have started: it was "
                    "written without averaging"
                )
            return
        if not isinstance(plain, dict) or set(plain) != {"count", "state"}:
            raise CheckpointError(f"{where} must be a dict with 'count' and 'state'")
        count = plain["count"]
        if isinstance(count, bool) or not isinstance(count, int) or count != expected:
            raise CheckpointError(
                f"{where}: count is {count!r}, average_from={self.start} at iteration "
                f"{iteration} gives {expected}"
            )
        state = plain["state"]
        if not isinstance(state, dict):
            raise CheckpointError(f"{where}: state must be a dict of named tensors")
        check_policy_state(path, self.policy, state)
        self.policy.load_state_dict(state)
        self.count = count


__all__ = ["PolicyAverage", "check_average_from"]
