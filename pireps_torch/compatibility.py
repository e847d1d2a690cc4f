"""`check_compatible`: task, policy and algorithm fit together, checked once before training.

Everything the library later calls on the three parts is checked here, so a run fails
before it writes anything, with a message that names what is missing or mismatched,
instead of an AttributeError or a shape error in the middle of an update.
"""

from __future__ import annotations

import torch

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.describe import class_path
from pireps_torch.dynamics.base import Dynamics
from pireps_torch.policies.base import Policy
from pireps_torch.tasks.base import Task
from pireps_torch.validation import ConfigError, protocol_members


def check_compatible(*, task: Task, policy: Policy, algorithm: Algorithm) -> None:
    """The parts fit together.

    Checks, in order: each part has every member of its protocol (`Task` and its
    `Dynamics`, `Policy`, `Algorithm`); the policy covers the task's horizon and
    dimensions; the algorithm accepts the task (``check_task``) and the policy (``check_policy``: the capabilities
    its options need, e.g. an exploration covariance for ``entropy_loss_bound``); the
    policy is on the task's dtype and device and commands (2, m) for two of its states.

    Raises:
        ConfigError: naming the part, the setting and what is missing or mismatched.
    """
    _check_protocol("task", task, Task)
    _check_protocol("task.dynamics", task.dynamics, Dynamics)
    _check_protocol("policy", policy, Policy)
    _check_protocol("algorithm", algorithm, Algorithm)
    sizes = (
        ("horizon", policy.horizon, task.horizon),
        ("state_dim", policy.state_dim, task.state_dim),
        ("action_dim", policy.action_dim, task.action_dim),
    )
    for name, have, want in sizes:
        if have != want:
            raise ConfigError(
                f"policy.{name}={have!r} does not fit the task, whose {name} is {want}; "
                f"leave policy.{name} unset, the policy takes it from the task"
            )
    algorithm.check_task(task)
    algorithm.check_policy(policy)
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


def _check_protocol(part: str, obj: object, protocol: type) -> None:
    """Raise `ConfigError` naming the members of ``protocol`` that ``obj`` lacks."""
    if isinstance(obj, protocol):
        return
    missing = [name for name in protocol_members(protocol) if not hasattr(obj, name)]
    raise ConfigError(
        f"{part}: {class_path(type(obj))} lacks {', '.join(missing) or 'members'} of the "
        f"{protocol.__name__} protocol ({protocol.__module__}); the library calls them"
    )
