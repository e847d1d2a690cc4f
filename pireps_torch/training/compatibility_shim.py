"""MERGE: today's copy of `check_compatible`, moved here unchanged from trainer.py.

Core moves it to ``pireps_torch.compatibility.check_compatible`` (calling the algorithm's
``check_task`` directly); at merge delete this file and import that one in
``training/loop.py`` and ``train.py``.
"""

from __future__ import annotations

import torch

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.checkpoint import class_path
from pireps_torch.policies.base import Policy
from pireps_torch.tasks.base import Task
from pireps_torch.validation import ConfigError


def check_compatible(*, task: Task, policy: Policy, algorithm: Algorithm) -> None:
    """The parts fit together: the policy covers the task's horizon and dimensions, on the
    task's dtype and device, the algorithm has what the trainer calls, and an algorithm with
    a ``check_task(task)`` accepts the task.

    Raises:
        ConfigError: naming the mismatched settings.
    """
    for name in ("num_samples", "init_state", "update"):
        if not hasattr(algorithm, name):
            raise ConfigError(
                f"algorithm: {class_path(algorithm)} has no {name!r} (see the Algorithm protocol)"
            )
    for name in ("horizon", "state_dim", "action_dim"):
        have, want = getattr(policy, name, None), getattr(task, name)
        if have != want:
            raise ConfigError(
                f"policy.{name}={have!r} does not fit the task, whose {name} is {want}; "
                f"leave policy.{name} unset, the policy takes it from the task"
            )
    if hasattr(algorithm, "check_task"):
        algorithm.check_task(task)
    probe = task.initial_state(2, torch.Generator(task.noise_cov.device).manual_seed(0))
    tensors = [
        t for t in policy.state_dict().values() if torch.is_tensor(t) and t.is_floating_point()
    ]
    if tensors and (tensors[0].dtype, tensors[0].device) != (probe.dtype, probe.device):
        raise ConfigError(
            f"the policy is {tensors[0].dtype} on {tensors[0].device} but the task is {probe.dtype} "
            f"on {probe.device}; policy.dtype/policy.device must match task.dtype/task.device "
            "(set the top-level dtype and device, which both follow)"
        )
    try:
        command = policy.mean(0, probe)
    except RuntimeError as err:  # e.g. tensors on two devices, or two dtypes
        raise ConfigError(
            f"the policy cannot act on the task's states ({probe.dtype} on {probe.device}): {err}"
        ) from err
    want = (2, task.action_dim)
    got = (tuple(command.shape), command.dtype, command.device)
    if got != (want, probe.dtype, probe.device):
        raise ConfigError(
            f"the policy's command for 2 states of the task is {got[0]} {got[1]} on {got[2]}; "
            f"expected {want} {probe.dtype} on {probe.device}"
        )
