"""The `Algorithm` protocol: what the trainer needs of a policy-search method."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from pireps_torch.policies.base import Policy
from pireps_torch.rollout import Trajectories
from pireps_torch.tasks.base import Task


@runtime_checkable
class Algorithm(Protocol):
    """An update rule that turns a batch of trajectories into a new policy.

    Two optional methods, which the trainer calls where an algorithm defines them:
    ``rollouts_at(iteration) -> int`` (trajectories to collect at that iteration, instead of
    ``num_samples``; model-based PI-REPS) and ``check_task(task)`` (raise `ConfigError` for
    a task the algorithm cannot work on, before anything runs).

    Attributes:
        num_samples: N trajectories per iteration.
    """

    num_samples: int

    def init_state(self) -> Any:
        """The algorithm's state before the first iteration (explicit, e.g. a dataclass)."""
        ...

    def update(
        self, task: Task, policy: Policy, trajectories: Trajectories, state: Any
    ) -> tuple[Any, dict[str, float]]:
        """Update ``policy`` in place from trajectories sampled from it.

        Returns:
            The new state and scalar metrics tagged ``dual/…``, ``policy/…``, ``time/…``.
        """
        ...
