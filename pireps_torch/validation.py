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
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


def check_non_negative(name: str, value: float) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value < 0
    ):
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
    """``torch.float64`` from ``"float64"`` (configs spell dtypes as strings); float32 and
    float64 only (the Cholesky factors and the dual need them)."""
    if isinstance(dtype, torch.dtype) and dtype in _DTYPES.values():
        return dtype
    if isinstance(dtype, str) and dtype in _DTYPES:
        return _DTYPES[dtype]
    raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")


# ---------------------------------------------------------------- arguments of library calls
# Checked once per call, on attributes only (shape, dtype, device): no per-sample work.


def check_count(name: str, value: object) -> int:
    """``value`` as a sample count: an integer >= 1 (a bool or a float is refused).

    Raises:
        TypeError: not an integer. ValueError: < 1.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        if torch.is_tensor(value) or not hasattr(value, "__index__") or isinstance(value, bool):
            raise TypeError(
                f"{name} must be an integer >= 1, got {value!r} ({type(value).__name__})"
            )
        value = value.__index__()  # numpy integers
    if value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def check_step(t: object, horizon: int) -> int:
    """``t`` as a control step: an integer in 0 … horizon−1 (a negative index would silently
    read the steps from the end; a float or a bool is refused; a 0-d integer tensor is taken).

    Raises:
        TypeError: not an integer. IndexError: out of range.
    """
    if type(t) is not int:
        if (
            isinstance(t, bool)
            or not hasattr(t, "__index__")
            or (torch.is_tensor(t) and (t.ndim != 0 or t.is_floating_point()))
        ):
            raise TypeError(
                f"t must be an integer step in 0 … {horizon - 1}, got {t!r} ({type(t).__name__})"
            )
        t = t.__index__()
    if not 0 <= t < horizon:
        raise IndexError(
            f"t must be a step in 0 … {horizon - 1} (the policy's horizon is {horizon}), got {t}"
        )
    return t


def check_tensor(
    name: str,
    value: object,
    *,
    last: int | None,
    dtype: torch.dtype,
    device: torch.device,
    min_ndim: int = 1,
    owner: str = "the policy",
) -> torch.Tensor:
    """``value`` is a tensor of ``dtype`` on ``device`` with at least ``min_ndim``
    dimensions and last dimension ``last`` (None: any); attribute compares only.

    Raises:
        TypeError: not a tensor, or of another dtype. ValueError: another shape or device.
    """
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype != dtype:
        raise TypeError(
            f"{name} is {value.dtype} but {owner} is {dtype}; convert it with {name}.to({dtype}) "
            f"(or build {owner} with dtype={str(dtype).removeprefix('torch.')!r})"
        )
    if value.device != device:
        raise ValueError(
            f"{name} is on {value.device} but {owner} is on {device}; move it with {name}.to({str(device)!r})"
        )
    if value.ndim < min_ndim or (last is not None and value.shape[-1] != last):
        want = (
            "("
            + ", ".join(["…"] * max(min_ndim - 1, 1) + [str(last) if last is not None else "…"])
            + ")"
        )
        raise ValueError(f"{name} must have shape {want}, got {tuple(value.shape)}")
    return value


def is_finite(value: torch.Tensor) -> bool:
    """Whether every entry of ``value`` is finite, from one sum.

    A NaN or ±Inf anywhere makes the sum non-finite, so a finite sum proves the tensor
    finite; only a non-finite sum, which finite entries that overflow when added also give,
    is checked entry by entry. On CPU the sum is 10-25× cheaper than
    ``torch.isfinite(value).all()``, which builds full-size temporaries
    (docs/performance.md, "Finite checks and the features' buffer").
    """
    if not (value.is_floating_point() or value.is_complex()):
        return True  # integers and booleans are always finite
    if bool(torch.isfinite(value.detach().sum())):
        return True
    return bool(torch.isfinite(value).all())


def check_finite(name: str, value: torch.Tensor) -> None:
    """No NaN or Inf in ``value`` (`is_finite`), else a ValueError naming how many."""
    if not is_finite(value):
        bad = int((~torch.isfinite(value)).sum())
        raise ValueError(
            f"{name} holds {bad} NaN/Inf value(s) of {value.numel()}; it must be finite"
        )


def check_generator(generator: object, device: torch.device) -> None:
    """``generator`` is None or a torch.Generator on ``device``."""
    if generator is None:
        return
    if not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator or None, got {generator!r}; seed one with "
            "torch.Generator().manual_seed(seed)"
        )
    if generator.device.type != device.type:
        raise ValueError(
            f"generator is on {generator.device} but the task is on {device}; use "
            f"torch.Generator({str(device)!r}).manual_seed(seed)"
        )


def protocol_members(protocol: type) -> list[str]:
    """The attributes and methods a ``typing.Protocol`` declares (its own and its bases'),
    for messages that name what an object lacks."""
    names: set[str] = set()
    for base in protocol.__mro__:
        if base is object or base.__module__ == "typing":
            continue
        names |= set(inspect.get_annotations(base))
        names |= {
            k
            for k, v in vars(base).items()
            if not k.startswith("_") and (callable(v) or isinstance(v, property))
        }
    return sorted(names)
