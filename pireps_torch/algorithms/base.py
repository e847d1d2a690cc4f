"""The `Algorithm` protocol: what the trainer needs of a policy-search method."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from pireps_torch.describe import SelfDescribing
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import Trajectories
from pireps_torch.tasks.base import Task


@runtime_checkable
class Algorithm(Protocol):
    """An update rule that turns a batch of trajectories into a new policy.

    The trainer calls exactly these; `AlgorithmDefaults` gives the three checks and
    ``rollouts_at`` their usual meaning for an algorithm of your own.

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

    def rollouts_at(self, iteration: int) -> int:
        """Trajectories to collect at ``iteration`` (1-based): ``num_samples``, or e.g. a
        larger first batch (model-based PI-REPS). A pure function of the iteration, so a
        resumed run counts the same samples."""
        ...

    def check_task(self, task: Task) -> None:
        """Raise `ConfigError` for a task the algorithm cannot work on, before anything runs."""
        ...

    def check_policy(self, policy: Policy) -> None:
        """Raise `ConfigError` for a policy that lacks a capability the algorithm's options
        need (`pireps_torch.policies.require_capability`), before anything runs."""
        ...


class AlgorithmDefaults(SelfDescribing):
    """The usual `Algorithm` methods besides ``init_state`` and ``update``: ``num_samples``
    rollouts every iteration, every task and policy accepted, and the constructor
    arguments recorded (`SelfDescribing`)."""

    num_samples: int

    def rollouts_at(self, iteration: int) -> int:
        """``num_samples`` at every iteration."""
        return self.num_samples

    def check_task(self, task: Task) -> None:
        """Every task is accepted."""

    def check_policy(self, policy: Policy) -> None:
        """Every policy is accepted."""
