"""Checkpoints: plain tensors and containers only, loaded with ``weights_only=True``.

A checkpoint never holds a pickled object, so loading one executes no code from the file.
The policy is rebuilt from its class path, which must name a class in
``pireps_torch.policies``, and its keyword arguments.
"""

from __future__ import annotations

import importlib
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

FORMAT = "pireps_torch.checkpoint/1"
REQUIRED_KEYS = ("format", "iteration", "policy_class", "policy_kwargs", "policy_state")
POLICY_PACKAGE = "pireps_torch.policies."


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, malformed, unsafe or of another format."""


def save_checkpoint(
    path: str | os.PathLike,
    *,
    policy: torch.nn.Module,
    policy_kwargs: dict[str, Any],
    iteration: int,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write atomically (temp file, then rename), so a crash never leaves half a file.

    Args:
        path: destination file.
        policy: an ``nn.Module`` policy from ``pireps_torch.policies``.
        policy_kwargs: the keyword arguments that rebuild it (plain values only).
        iteration: iterations completed.
        extra: more plain data (config, RNG states, metrics).
    """
    cls = type(policy)
    payload = {
        "format": FORMAT,
        "iteration": int(iteration),
        "policy_class": f"{cls.__module__}.{cls.__qualname__}",
        "policy_kwargs": dict(policy_kwargs),
        "policy_state": policy.state_dict(),
        **(extra or {}),
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and validate a checkpoint with ``torch.load(..., weights_only=True)``.

    Raises:
        CheckpointError: naming the file and what is wrong with it.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"checkpoint {path} could not be read: it is not a torch.save archive")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"checkpoint {path} was refused: it holds objects other than tensors and plain "
            f"containers, and loading it could run code ({err.__class__.__name__}: {str(err)[:200]})"
        ) from err
    except Exception as err:  # truncated, not a torch file, …
        raise CheckpointError(f"checkpoint {path} could not be read: {err}") from err
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(payload).__name__}, expected a dict")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks the keys {missing}")
    if payload["format"] != FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {payload['format']!r}, expected {FORMAT!r}")
    return payload


def load_policy(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> torch.nn.Module:
    """Rebuild the trained policy of a checkpoint (a file, or a run directory holding one).

    Example:
        >>> policy = load_policy("outputs/2026-12-13/10-00-00")
        >>> u = policy.act(t, x)
    """
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    payload = load_checkpoint(path, map_location=map_location)
    target = payload["policy_class"]
    if not (isinstance(target, str) and target.startswith(POLICY_PACKAGE)):
        raise CheckpointError(f"checkpoint {path}: policy_class {target!r} is not in {POLICY_PACKAGE}*")
    module_name, _, class_name = target.rpartition(".")
    cls = getattr(importlib.import_module(module_name), class_name, None)
    if not isinstance(cls, type) or not issubclass(cls, torch.nn.Module):
        raise CheckpointError(f"checkpoint {path}: policy_class {target!r} is not a policy class")
    state = payload["policy_state"]
    kwargs = dict(payload["policy_kwargs"])
    first = next(iter(state.values()), None)
    if isinstance(first, torch.Tensor):
        kwargs.update(dtype=first.dtype, device=first.device)
    policy = cls(**kwargs)
    try:
        policy.load_state_dict(state)
    except (RuntimeError, KeyError) as err:
        raise CheckpointError(f"checkpoint {path}: the policy state does not fit {target}: {err}") from err
    return policy
