"""Argument checks shared by the constructors.

Every message starts with the argument's name, which is also its config key, so the
command line can prefix the config group (``algorithm.kl_bound must be > 0, got -1``).
"""

from __future__ import annotations

import inspect
import math

import torch


class ConfigError(ValueError):
    """A configuration value is out of range, of the wrong type, or inconsistent."""


def check_positive(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


def check_non_negative(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")


def check_int_at_least(name: str, value: int, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{name} must be an integer >= {low}, got {value!r}")


def check_positive_int(name: str, value: int) -> None:
    check_int_at_least(name, value, 1)


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")


def check_bool(name: str, value: bool) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{name} must be true or false, got {value!r}")


DEVICE_TYPES = ("cpu", "cuda", "mps")


def check_device(name: str, value: str | torch.device) -> torch.device:
    """The device ``value`` names, if this machine has it; else a `ConfigError` saying why."""
    allowed = "'cpu', 'cuda', 'cuda:N' or 'mps'"
    if not isinstance(value, (str, torch.device)):
        raise ConfigError(f"{name} must be {allowed}, got {value!r}")
    try:
        device = torch.device(value)
    except RuntimeError as err:
        raise ConfigError(f"{name} must be {allowed}, got {value!r}") from err
    if device.type not in DEVICE_TYPES:
        raise ConfigError(f"{name} must be {allowed}, got {value!r}")
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            build = "a CUDA build" if torch.backends.cuda.is_built() else "a CPU-only build"
            raise ConfigError(
                f"{name}={value!r} but no CUDA device is available here (torch {torch.__version__}, "
                f"{build}); use {name}=cpu"
            )
        if device.index is not None and device.index >= count:
            raise ConfigError(
                f"{name}={value!r} but this machine has {count} CUDA device(s): "
                f"{', '.join(f'cuda:{i}' for i in range(count))}"
            )
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"{name}={value!r} but MPS is not available here; use {name}=cpu")
    return device


_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def resolve_dtype(dtype: torch.dtype | str) -> torch.dtype:
    """``torch.float64`` from ``"float64"`` (configs spell dtypes as strings)."""
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype not in _DTYPES:
        raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
    return _DTYPES[dtype]


def protocol_members(protocol: type) -> list[str]:
    """The attributes and methods a ``typing.Protocol`` declares (its own and its bases'),
    for messages that name what an object lacks."""
    names: set[str] = set()
    for base in protocol.__mro__:
        if base is object or base.__module__ == "typing":
            continue
        names |= set(inspect.get_annotations(base))
        names |= {
            k for k, v in vars(base).items()
            if not k.startswith("_") and (callable(v) or isinstance(v, property))
        }
    return sorted(names)
