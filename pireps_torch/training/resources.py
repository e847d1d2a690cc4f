"""What a run needs of the machine before it starts: memory for one iteration, a directory it holds.

`check_memory` estimates the bytes of one iteration's largest batch (the training rollouts,
the dual's design rows, the weighted fit, or the evaluation rollouts) and refuses a run that
cannot fit in what the machine has free, naming the key to lower. `hold_directory` takes an
exclusive lock on ``<run dir>/.lock`` (``fcntl.flock``) for the life of the run; the operating
system drops it when the process ends, however it ends, so a killed run never leaves a
directory stuck, and a second run into a busy directory is refused before it writes anything.
"""

from __future__ import annotations

import errno
import fcntl
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pireps_torch.algorithms.features import num_quadratic_features
from pireps_torch.validation import ConfigError

LOCK_NAME = ".lock"
# Headroom on the count of `iteration_bytes`. The count alone is already above what one
# iteration takes (double-link swing-up, one rollout and one PI-REPS update, growth of the peak
# resident memory: 480 MB at N = 20000 and 773 MB at N = 40000, against 636 and 1272 MB
# counted), so none is added.
SLACK = 1.0


def iteration_bytes(*, task: Any, policy: Any, num_samples: int) -> int:
    """Bytes of the tensors one batch of ``num_samples`` rollouts and its update hold at once.

    Per sample and step: the state (n), the command, the noise and the total control (3m),
    reward and log-ratio (2), the dual's quadratic state features and their whitened copy
    (its design rows; 2·(n(n+3)/2 + 1)), the fit's design row and its weighted copy
    (2·(n + 1 + m)); all in the task's dtype, times `SLACK`. An upper bound: the temporaries
    of one step are freed before the next.
    """
    n, m, horizon = task.state_dim, task.action_dim, task.horizon
    features = num_quadratic_features(n) + 1
    per_step = n + 3 * m + 2 + 2 * features + 2 * (n + 1 + m)
    itemsize = torch.empty((), dtype=task.noise_cov.dtype).element_size()
    return int(SLACK * (horizon + 1) * num_samples * per_step * itemsize)


def _read_int(path: str) -> int | None:
    try:
        text = Path(path).read_text().split()[0]
    except (OSError, IndexError):
        return None
    return int(text) if text.isdigit() else None


def available_bytes(device: torch.device) -> tuple[int | None, str]:
    """Free memory where the run's tensors live, and where the figure comes from.

    CUDA: ``torch.cuda.mem_get_info``. CPU: ``MemAvailable`` of /proc/meminfo, capped by the
    cgroup's limit minus its usage when one is set. (None, why) when it cannot be known.
    """
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free), f"free on {device} (torch.cuda.mem_get_info)"
    if device.type != "cpu":
        return None, f"unknown on {device}"
    free, source = None, "MemAvailable in /proc/meminfo"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                free = int(line.split()[1]) * 1024
    except OSError:
        pass
    if free is None:
        try:
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            source = "free physical pages (os.sysconf)"
        except (ValueError, OSError):
            return None, "unknown (no /proc/meminfo)"
    limit = _read_int("/sys/fs/cgroup/memory.max")  # "max" (no limit) reads as None
    if limit is not None:
        left = limit - (_read_int("/sys/fs/cgroup/memory.current") or 0)
        if left < free:
            free, source = max(left, 0), "left under the cgroup's memory.max"
    return free, source


def _gigabytes(n: int) -> str:
    return f"{n / 1e9:.3g} GB"


def check_memory(
    *,
    task: Any,
    policy: Any,
    algorithm: Any,
    eval_samples: int,
    device: torch.device,
    processes: int = 1,
    processes_here: int | None = None,
) -> None:
    """Refuse a run whose largest batch cannot fit in free memory.

    In a data-parallel run each of the ``processes`` holds its share of every batch
    (⌈N/P⌉ samples), and the ``processes_here`` that share this machine's memory (default:
    all of them) together hold that many shares; on CUDA each process has a device of its
    own, so one share is compared with its free memory.

    Raises:
        ConfigError: naming the key whose batch needs the most, the estimate and what is free.
    """
    batches = {"algorithm.num_samples": int(algorithm.rollouts_at(1)), "eval_samples": eval_samples}
    final = getattr(algorithm, "num_samples_final", None)  # a schedule of N ends there
    if final is not None:
        batches["algorithm.num_samples_final"] = int(final)
    nested = getattr(algorithm, "pireps", None)  # model-based: the virtual rollouts
    if nested is not None and hasattr(nested, "num_samples"):
        batches["algorithm.pireps.num_samples"] = int(nested.num_samples)
    key = max(batches, key=batches.get)
    share = -(-batches[key] // processes)
    here = 1 if device.type == "cuda" else (processes if processes_here is None else processes_here)
    need = here * iteration_bytes(task=task, policy=policy, num_samples=share)
    free, source = available_bytes(device)
    if free is not None and need > free:
        per = "" if processes == 1 else f" ({here} of {processes} processes on this machine)"
        raise ConfigError(
            f"{key}={batches[key]}: one iteration needs about {_gigabytes(need)} of memory{per}, "
            f"{_gigabytes(free)} is available ({source}); lower {key}"
        )


@dataclass
class _Held:
    fd: int
    count: int


_HELD: dict[Path, _Held] = {}


def _not_writable(path: Path, err: OSError) -> ConfigError:
    return ConfigError(f"output directory {path} is not writable: {err.strerror or err}")


def _holder(fd: int) -> str:
    try:
        pid = os.pread(fd, 32, 0).decode().strip()
    except OSError:
        pid = ""
    return f" (pid {pid})" if pid.isdigit() else ""


def directory_busy(output_dir: str | os.PathLike) -> str | None:
    """Why ``output_dir`` is in use by another process (None if it is not); touches nothing."""
    path = Path(output_dir).resolve()
    if path in _HELD:
        return None
    try:
        fd = os.open(path / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None  # no lock file: nobody holds it
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return f"{path} is in use by another run{_holder(fd)}; wait for it or choose another output directory"
    finally:
        os.close(fd)
    return None


def hold_directory(output_dir: str | os.PathLike) -> Path:
    """Create ``output_dir`` if needed and lock it for this process until `release_directory`.

    Re-entrant within a process (the command line holds it before Hydra writes, the trainer
    again while it runs).

    Raises:
        ConfigError: the directory is in use by another run, or is not writable.
    """
    path = Path(output_dir).resolve()
    held = _HELD.get(path)
    if held is not None:
        held.count += 1
        return path
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd = os.open(path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise _not_writable(path, err) from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        holder = _holder(fd)
        os.close(fd)
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise ConfigError(
                f"{path} is in use by another run{holder}; wait for it or choose another "
                "output directory"
            ) from err
        raise _not_writable(path, err) from err
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
    except OSError:
        pass  # the pid is only for the message; the lock is what counts
    _HELD[path] = _Held(fd, 1)
    return path


def release_directory(output_dir: str | os.PathLike) -> None:
    """Undo one `hold_directory`; the last one drops the lock (the file stays, unlocked)."""
    path = Path(output_dir).resolve()
    held = _HELD.get(path)
    if held is None:
        return
    held.count -= 1
    if held.count == 0:
        del _HELD[path]
        os.close(held.fd)
