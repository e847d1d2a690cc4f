"""Checkpoints: plain tensors and containers only, loaded with ``weights_only=True``.

A checkpoint never holds a pickled object, so loading one executes no code from the file.
The policy is rebuilt from its class path and the keyword arguments it stated itself
(``policy.constructor_arguments()``, `pireps_torch.describe`), so a checkpoint written by
the command line and one written from plain Python load alike. The class path only
selects among classes the caller already has: the built-in policy families, the classes
registered with `register_policy`, and those passed as ``allowed``; no module the file
names is imported.

Algorithm state (what `Algorithm.init_state` returns and ``update`` threads through the
iterations) is stored as plain values too (`state_to_plain`) and rebuilt on resume against
a fresh ``init_state()`` as template (`state_from_plain`). That works by itself for a
dataclass, a NamedTuple, a dict, a list or tuple of tensors, numbers, strings and None
(nested as deep as wanted). Any other state type defines ``state_dict()`` (plain values)
and ``load_state_dict(plain)`` (returns the restored state) on the state object.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import io
import math
import os
import pickle
import re
import tempfile
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch

from pireps_torch.describe import class_path as _class_path_of_type
from pireps_torch.describe import describe
from pireps_torch.validation import is_finite

FORMAT = "pireps_torch.checkpoint/1"
# A run with average_from stores the running mean of its iterates under this key
# (pireps_torch.training.averaging): {"count": int, "state": the mean's state_dict}.
AVERAGE_KEY = "policy_average"
REQUIRED_KEYS = ("format", "iteration", "policy_class", "policy_kwargs", "policy_state")


CHECKPOINT_NAME = "checkpoint.pt"
_SCALARS = (bool, int, float, str, type(None))


@runtime_checkable
class PlainState(Protocol):
    """An algorithm state of its own type that converts itself to and from plain values."""

    def state_dict(self) -> Any:
        """The state as plain values (tensors, numbers, strings, None, containers)."""
        ...

    def load_state_dict(self, plain: Any) -> Any:
        """The state restored from `state_dict`'s values (returned, or None when in place)."""
        ...


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, malformed, unsafe or of another format."""


def checkpoint_file(path: str | os.PathLike) -> Path:
    """The checkpoint of a run directory, or ``path`` itself if it names a file."""
    path = Path(path)
    return path / CHECKPOINT_NAME if path.is_dir() else path


def class_path(obj: object) -> str:
    """``"module.QualName"`` of ``obj``'s class."""
    return _class_path_of_type(type(obj))


def save_checkpoint(
    path: str | os.PathLike,
    *,
    policy: torch.nn.Module,
    iteration: int,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write atomically (temp file, then rename), so a crash never leaves half a file.

    Args:
        path: destination file.
        policy: an ``nn.Module`` policy that states its constructor arguments
            (``constructor_arguments()``, e.g. any of ``pireps_torch.policies``); they are
            stored with its class path and ``state_dict``.
        iteration: iterations completed.
        extra: more plain data (config, RNG states, metrics, ``describe(task)``).

    Raises:
        pireps_torch.describe.DescriptionError: the policy does not describe itself.
        CheckpointError: ``extra`` holds something a safe checkpoint cannot.
    """
    description = describe(policy)
    payload = {
        "format": FORMAT,
        "iteration": int(iteration),
        "policy_class": description["class"],
        "policy_kwargs": description["kwargs"],
        "policy_state": policy.state_dict(),
        **(extra or {}),
    }
    check_plain(payload, "checkpoint")  # what weights_only=True could not load is never written
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return write_atomically(path, buffer.getvalue())


def write_atomically(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temp file of this process, then rename.

    A crash, a full disk or a second writer leaves the previous file or the new one, never
    half a file, and no temp file behind.

    Raises:
        OSError: the write failed (``errno.ENOSPC``: the disk is full); ``path`` is as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0o022)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # as open() would make it, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError) and not err.filename:  # a failed write names no file
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    return path


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` says the file system (or the user's quota) is full."""
    return isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)


def check_plain(obj: Any, where: str) -> None:
    """Raise `CheckpointError` unless ``obj`` is tensors, numbers, strings, None and containers."""
    if isinstance(obj, (torch.Tensor, *_SCALARS)):
        return
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            if not isinstance(key, (str, int)):
                raise CheckpointError(f"{where} has a key of type {type(key).__name__}: {key!r}")
            check_plain(value, f"{where}[{key!r}]")
        return
    if isinstance(obj, (list, tuple)) and not hasattr(obj, "_fields"):
        for i, value in enumerate(obj):
            check_plain(value, f"{where}[{i}]")
        return
    raise CheckpointError(
        f"{where} is of type {type(obj).__module__}.{type(obj).__qualname__}, which a safe checkpoint "
        "cannot hold (only tensors, numbers, strings, None, dicts, lists and tuples)"
    )


def state_to_plain(state: Any, where: str = "algorithm state") -> Any:
    """Algorithm state as plain values (see the module docstring for what is supported)."""
    if isinstance(state, PlainState):
        plain = state.state_dict()
        check_plain(plain, f"{where}.state_dict()")
        return plain
    if dataclasses.is_dataclass(state) and not isinstance(state, type):
        names = [f.name for f in dataclasses.fields(state) if f.init]
        return {k: state_to_plain(getattr(state, k), f"{where}.{k}") for k in names}
    if isinstance(state, tuple) and hasattr(state, "_fields"):  # NamedTuple
        return {k: state_to_plain(getattr(state, k), f"{where}.{k}") for k in state._fields}
    if isinstance(state, Mapping):
        return {k: state_to_plain(v, f"{where}[{k!r}]") for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(state_to_plain(v, f"{where}[{i}]") for i, v in enumerate(state))
    if isinstance(state, torch.Tensor):
        return state.detach()
    if isinstance(state, _SCALARS):
        return state
    raise CheckpointError(
        f"{where} is of type {type(state).__qualname__}, which cannot be checkpointed as plain values; "
        "give it state_dict() and load_state_dict(plain) (see pireps_torch.checkpoint)"
    )


def state_from_plain(
    template: Any, plain: Any, *, device: torch.device | None = None, where: str = "algorithm state"
) -> Any:
    """Rebuild algorithm state from `state_to_plain`'s values, shaped like ``template``.

    Args:
        template: a fresh ``algorithm.init_state()``; it gives the types (dataclass,
            NamedTuple, …) and the devices of its tensors. The values all come from ``plain``.
        plain: what `state_to_plain` stored.
        device: where tensors go that the template has no counterpart for (e.g. the entries
            of a list that grew during training); None leaves them on the CPU.
    """
    if isinstance(template, PlainState):
        restored = template.load_state_dict(plain)  # a new state, or None when done in place
        return restored if isinstance(restored, type(template)) else template

    def rebuild(sub_template: Any, sub_plain: Any, key: str) -> Any:
        return state_from_plain(sub_template, sub_plain, device=device, where=f"{where}{key}")

    fields = None
    if dataclasses.is_dataclass(template) and not isinstance(template, type):
        fields = [f.name for f in dataclasses.fields(template) if f.init]
    elif isinstance(template, tuple) and hasattr(template, "_fields"):
        fields = list(template._fields)
    if fields is not None:
        if not isinstance(plain, Mapping) or set(plain) != set(fields):
            got = sorted(plain) if isinstance(plain, Mapping) else type(plain).__name__
            raise CheckpointError(
                f"{where}: the checkpoint holds {got}, {type(template).__qualname__} has {fields}"
            )
        values = {k: rebuild(getattr(template, k), plain[k], f".{k}") for k in fields}
        return type(template)(**values)
    if isinstance(plain, Mapping):
        sub = template if isinstance(template, Mapping) else {}
        return {k: rebuild(sub.get(k), v, f"[{k!r}]") for k, v in plain.items()}
    if isinstance(plain, (list, tuple)):
        sub = list(template) if isinstance(template, (list, tuple)) else []
        items = [
            rebuild(sub[i] if i < len(sub) else None, v, f"[{i}]") for i, v in enumerate(plain)
        ]
        return type(plain)(items)
    if isinstance(plain, torch.Tensor):
        target = template.device if isinstance(template, torch.Tensor) else device
        return plain if target is None else plain.to(device=target)
    return plain


def load_checkpoint(
    path: str | os.PathLike, *, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load and validate a checkpoint with ``torch.load(..., weights_only=True)``.

    Args:
        path: the file, or a run directory holding ``checkpoint.pt``.

    Raises:
        CheckpointError: naming the file and what is wrong with it.
    """
    path = checkpoint_file(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"checkpoint {path} could not be read: it is not a torch.save archive"
        )
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(
            r"WeightsUnpickler error: ([^\n]*?)(?:\. Please|$)", str(err), re.MULTILINE
        )
        what = found.group(1) if found else str(err).splitlines()[0][:200]
        raise CheckpointError(
            f"checkpoint {path} was refused: it holds a pickled object, not only tensors and plain "
            f"containers ({what}); loading it could run code from the file. Open it with "
            "torch.load(..., weights_only=False) only if you trust where it came from"
        ) from err
    except Exception as err:  # truncated, not a torch file, …
        raise CheckpointError(f"checkpoint {path} could not be read: {err}") from err
    if not isinstance(payload, dict):
        raise CheckpointError(
            f"checkpoint {path} holds a {type(payload).__name__}, expected a dict"
        )
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks the keys {missing}")
    if payload["format"] != FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {payload['format']!r}, expected {FORMAT!r}"
        )
    iteration = payload["iteration"]
    if isinstance(iteration, bool) or not isinstance(iteration, int) or iteration < 0:
        raise CheckpointError(
            f"checkpoint {path}: iteration must be an integer >= 0, got {iteration!r}"
        )
    if not isinstance(payload["policy_class"], str):
        raise CheckpointError(
            f"checkpoint {path}: policy_class must be a class path, got {payload['policy_class']!r}"
        )
    if not isinstance(payload["policy_kwargs"], Mapping) or not all(
        isinstance(k, str) for k in payload["policy_kwargs"]
    ):
        raise CheckpointError(
            f"checkpoint {path}: policy_kwargs must be a dict of keyword arguments"
        )
    state = payload["policy_state"]
    if not isinstance(state, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise CheckpointError(f"checkpoint {path}: policy_state must be a dict of named tensors")
    return payload


def check_policy_state(
    path: str | os.PathLike, policy: torch.nn.Module, state: Mapping[str, Any]
) -> None:
    """Refuse a policy state that does not fit ``policy`` before it is loaded into it.

    The entries must be the policy's own (names, shapes, dtypes of ``policy.state_dict()``),
    floating-point ones finite, and every covariance (an entry named ``cov`` or ``…_cov``
    whose last two dimensions are square) symmetric positive definite. A policy may check
    more of its own invariants with a method ``check_state(state)`` raising ValueError.

    Raises:
        CheckpointError: naming the file and the entry.
    """
    own = policy.state_dict()
    where = f"checkpoint {path}: policy_state"
    if set(state) != set(own):
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        raise CheckpointError(
            f"{where} does not fit {class_path(policy)}: missing {missing}, unexpected {unexpected}"
        )
    for name, value in state.items():
        expected = own[name]
        if value.shape != expected.shape or value.dtype != expected.dtype:
            raise CheckpointError(
                f"{where}[{name!r}] is {value.dtype} of shape {tuple(value.shape)}, "
                f"{class_path(policy)} has {expected.dtype} of shape {tuple(expected.shape)}"
            )
        if value.is_floating_point() and not is_finite(value):
            bad = int((~torch.isfinite(value)).sum())
            raise CheckpointError(f"{where}[{name!r}] has {bad} NaN/Inf entries")
        if (
            (name == "cov" or name.endswith(("_cov", ".cov")))
            and value.dim() >= 2
            and value.shape[-1] == value.shape[-2]
        ):
            if value.numel() and not torch.allclose(
                value, value.transpose(-1, -2), rtol=1e-6, atol=1e-12
            ):
                raise CheckpointError(f"{where}[{name!r}] is not symmetric")
            if value.numel() and bool((torch.linalg.cholesky_ex(value).info != 0).any()):
                raise CheckpointError(f"{where}[{name!r}] is not positive definite")
    check = getattr(policy, "check_state", None)
    if callable(check):
        try:
            check(state)
        except ValueError as err:
            raise CheckpointError(f"{where}: {err}") from err


def check_finite_number(value: Any, what: str, *, at_least: float | None = None) -> None:
    """Raise `CheckpointError` unless ``value`` is a finite real number (≥ ``at_least``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (at_least is not None and value < at_least):
        bound = "" if at_least is None else f" >= {at_least:g}"
        raise CheckpointError(f"{what} must be a finite number{bound}, got {value!r}")


_REGISTERED_POLICIES: dict[str, type] = {}


def register_policy(cls: type) -> type:
    """Allow `load_policy` to rebuild policies of ``cls`` (a class of your own), in this process.

    Returns ``cls``, so it also works as a class decorator.

    Example:
        >>> @register_policy
        ... class ClippedLG(LinearGaussianPolicy): ...
    """
    if not (isinstance(cls, type) and issubclass(cls, torch.nn.Module)):
        raise TypeError(f"register_policy takes an nn.Module policy class, got {cls!r}")
    _REGISTERED_POLICIES[_class_path_of_type(cls)] = cls
    return cls


def allowed_policy_classes(allowed: Iterable[type] = ()) -> dict[str, type]:
    """The policy classes `load_policy` may rebuild, by class path: the built-in families,
    the registered classes and ``allowed``."""
    from pireps_torch.policies import LinearGaussianPolicy, MixturePolicy, MLPPolicy

    classes = [
        LinearGaussianPolicy,
        MLPPolicy,
        MixturePolicy,
        *_REGISTERED_POLICIES.values(),
        *allowed,
    ]
    for cls in classes:
        if not (isinstance(cls, type) and issubclass(cls, torch.nn.Module)):
            raise TypeError(f"allowed takes nn.Module policy classes, got {cls!r}")
    return {_class_path_of_type(cls): cls for cls in classes}


def load_policy(
    path: str | os.PathLike,
    *,
    map_location: str | torch.device = "cpu",
    allowed: Iterable[type] = (),
    iterate: bool = False,
) -> torch.nn.Module:
    """Rebuild the trained policy of a checkpoint (a file, or a run directory holding one).

    Args:
        path: the checkpoint file or its run directory.
        map_location: where the policy's tensors go.
        allowed: policy classes of your own that the checkpoint may name (besides the
            built-in ones and those registered with `register_policy`). The class is looked
            up among these; nothing named by the file is imported.
        iterate: for a run with ``average_from``, the last iterate (the policy the last
            rollouts were drawn from) instead of the running mean of the iterates, which
            is the run's result (`pireps_torch.training.averaging`). Ignored otherwise.

    Raises:
        CheckpointError: the file is unsafe or malformed, its class is not allowed (the
            message says how to allow it), or its state does not fit the class.

    Example:
        >>> policy = load_policy("outputs/2026-12-13/10-00-00")
        >>> u = policy.act(t, x)
        >>> mine = load_policy("runs/clipped", allowed=[ClippedLG])
    """
    path = checkpoint_file(path)
    payload = load_checkpoint(path, map_location=map_location)
    target = payload["policy_class"]
    classes = allowed_policy_classes(allowed)
    cls = classes.get(target) if isinstance(target, str) else None
    if cls is None:
        short = target.rpartition(".")[2] if isinstance(target, str) else "MyPolicy"
        raise CheckpointError(
            f"checkpoint {path}: policy class {target!r} is not allowed; allowed are the built-in "
            f"and registered classes ({', '.join(sorted(classes))}). If it is a class of your own, "
            f"import it and pass it: load_policy(path, allowed=[{short}]), or register it once: "
            f"pireps_torch.register_policy({short})"
        )
    state = payload["policy_state"]
    average = payload.get(AVERAGE_KEY)
    if average is not None and not iterate:
        if not isinstance(average, dict) or not isinstance(average.get("state"), dict):
            raise CheckpointError(
                f"checkpoint {path}: {AVERAGE_KEY} must be a dict with a 'state' of named tensors"
            )
        state = average["state"]
    kwargs = dict(payload["policy_kwargs"])
    # dtype and device from the first floating tensor (an integer counter must not decide them)
    first = next(
        (v for v in state.values() if isinstance(v, torch.Tensor) and v.is_floating_point()), None
    )
    if first is not None:
        kwargs.update(dtype=first.dtype, device=first.device)
    try:
        policy = cls(**kwargs)
    except Exception as err:  # a user's class may raise anything for arguments it cannot take
        raise CheckpointError(
            f"checkpoint {path}: {target} cannot be rebuilt from {kwargs}: {err}"
        ) from err
    check_policy_state(path, policy, state)
    try:
        policy.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError) as err:
        raise CheckpointError(
            f"checkpoint {path}: the policy state does not fit {target}: {err}"
        ) from err
    return policy
