"""How many math threads a run uses: never more than the CPUs it may use, and only where they pay.

torch's default is one intra-op thread per core of the machine. That is right for one
large run alone, and ruinous on a shared CPU: at the default N = 800 the iteration is bound by
per-op overhead, a second thread buys little even alone, and threads that wait on one
another at every op, on cores that other processes hold, make the run several times slower
(docs/performance.md, "How to use a machine"). `choose_threads` therefore takes the smallest of

- the CPUs this process may run on (``os.sched_getaffinity``), and torch's own default (one
  thread per physical core),
- the cgroup's CPU quota (v2 ``cpu.max``, v1 ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``),
- what the job was given: ``OMP_NUM_THREADS`` (joblib's workers set it to their share),
  ``SLURM_CPUS_PER_TASK``, a submitit launcher's ``cpus_per_task``,
- its share of the CPUs among the workers started beside it: torchrun's
  ``LOCAL_WORLD_SIZE`` processes, a joblib launcher's ``n_jobs`` concurrent jobs,
- the cores the load average at start leaves free (at least one),
- what pays at the run's size: one thread per `SAMPLES_PER_THREAD` samples of this process's
  share of the batch (``num_samples / WORLD_SIZE``), at least one,

and an integer ``threads`` overrides all of them. `apply_threads` sets torch's intra-op and
inter-op threads to the choice and logs it once, with the sources that limited it.

Where ``auto`` chooses one intra-op thread (the default N = 800) and the process was given
more CPUs (all but the load and the size above), the choice adds up to `MAX_HELPERS` helper
threads (`split_batch`): the dual's Gram products (`objective.moments`), the largest ops of
an iteration at small N, are split by problem between the caller and them. Unlike a second
intra-op thread, a helper does not spin at a barrier after every op: it sleeps between
products, a share that no helper has started when the caller is done with its own is taken
back by the caller, so on a busy machine a descheduled helper costs at most one product's
wait, not one at every op, and every problem's product is computed as on one thread (the
results are the same bits with and without helpers).
"""

from __future__ import annotations

import logging
import math
import os
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pireps_torch.validation import ConfigError

log = logging.getLogger(__name__)

AUTO = "auto"
# One thread per this many samples of a process's batch: a second thread from N = 40 000 on.
# Alone on a quiet 2-core machine a second thread buys 1.16× on a 20-iteration default run
# (N = 800) and 1.22× on an iteration at N = 80 000; beside other work it costs 3× and more at
# N = 800, where an op lasts microseconds and every op waits for a thread that was descheduled,
# and less at large N, where ops are long (docs/performance.md, "How to use a machine").
SAMPLES_PER_THREAD = 20_000
# At most this many helper threads beside the caller (`split_batch`): the 70 step problems of
# a default iteration then go in four shares of 17–18, and smaller shares gain less against
# the hand-off (0.1-0.2 ms). Measured with one helper only, on 2 cores.
MAX_HELPERS = 3

CGROUP_ROOT = Path("/sys/fs/cgroup")
PROC_CGROUP = Path("/proc/self/cgroup")


def check_threads(value: Any, name: str = "threads") -> None:
    """Refuse anything but ``'auto'`` (or None, the same) or an integer >= 1.

    Raises:
        ConfigError: naming ``name``, the value and what is allowed.
    """
    if value is None or value == AUTO:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be 'auto' or an integer >= 1, got {value!r}")


# ----------------------------------------------------------------------------- readers


def affinity_cpus() -> int | None:
    """The CPUs this process may run on (None where the OS does not say)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def _quota(text: str, period_text: str | None = None) -> float | None:
    """CPUs of a quota: v2 ``"<quota> <period>"`` / ``"max <period>"``, or v1 quota and period."""
    parts = text.split()
    if period_text is not None:
        parts = parts[:1] + period_text.split()[:1]
    if len(parts) < 2 or parts[0] in ("max", "-1"):
        return None
    try:
        quota, period = int(parts[0]), int(parts[1])
    except ValueError:
        return None
    return quota / period if quota > 0 and period > 0 else None


def _cgroup_dirs(root: Path, proc_cgroup: Path) -> tuple[list[Path], list[Path]]:
    """The v2 and v1 (cpu controller) directories of this process's cgroup and its parents."""
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        lines = []
    v2, v1 = [], []
    for line in lines:
        _, controllers, path = [*line.split(":", 2), "", ""][:3]
        relative = Path(path.strip().lstrip("/") or ".")
        chain = [relative, *relative.parents]
        if controllers == "":
            v2 += [root / p for p in chain]
        elif "cpu" in controllers.split(","):
            for mount in (root / controllers, root / "cpu", root / "cpu,cpuacct"):
                v1 += [mount / p for p in chain]
    return v2 or [root], v1


def cgroup_cpus(root: Path = CGROUP_ROOT, proc_cgroup: Path = PROC_CGROUP) -> float | None:
    """The CPU quota of this process's cgroup in CPUs (the tightest over its parents), or None
    where no quota is set or none can be read."""
    v2, v1 = _cgroup_dirs(root, proc_cgroup)
    found = []
    for directory in v2:
        try:
            found.append(_quota((directory / "cpu.max").read_text()))
        except OSError:
            continue
    for directory in v1:
        try:
            quota = (directory / "cpu.cfs_quota_us").read_text()
            period = (directory / "cpu.cfs_period_us").read_text()
        except OSError:
            continue
        found.append(_quota(quota, period))
    quotas = [q for q in found if q is not None]
    return min(quotas) if quotas else None


def load_average() -> float | None:
    """The one-minute load average (None where the OS has none)."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


# torch's own choice for this process (one per physical core, or OMP_NUM_THREADS), read before
# anything here changes it.
_TORCH_DEFAULT = torch.get_num_threads()


def torch_default_threads() -> int:
    """The intra-op threads torch chose for this process before `apply_threads` ran."""
    return _TORCH_DEFAULT


def machine_cpus() -> int:
    """The CPUs of the machine (or the container's view of the host), as the load counts them."""
    return os.cpu_count() or 1


# ----------------------------------------------------------------------------- the choice


@dataclass(frozen=True)
class ThreadChoice:
    """The intra-op and inter-op threads chosen, and why.

    Attributes:
        threads: intra-op threads (``torch.set_num_threads``).
        interop: inter-op threads (``torch.set_num_interop_threads``).
        requested: the ``threads`` setting: ``'auto'`` or the integer given.
        limits: every source read, as ``name → the threads it allows``.
        limited_by: the sources that set ``threads`` (those at the minimum), or
            ``('threads setting',)`` for an override.
        helpers: helper threads for `split_batch` (module docstring); 0 unless ``auto``
            chose one intra-op thread and the process was given more CPUs.
    """

    threads: int
    interop: int
    requested: int | str
    limits: dict[str, int] = field(default_factory=dict)
    limited_by: tuple[str, ...] = ()
    helpers: int = 0

    def describe(self) -> str:
        """One line for the log."""
        head = f"math threads: {self.threads} intra-op, {self.interop} inter-op"
        if self.helpers:
            plural = "s" if self.helpers > 1 else ""
            head += f", {self.helpers} helper{plural} for the dual's Gram products"
        if self.requested != AUTO:
            usable = self.limits.get("CPUs usable")
            over = (
                f"; more than the {usable} CPUs this process may use"
                if usable is not None and self.threads > usable
                else ""
            )
            return f"{head} (threads={self.requested} set{over})"
        reasons = ", ".join(f"{name} → {self.limits[name]}" for name in self.limited_by)
        others = ", ".join(
            f"{name} → {n}" for name, n in self.limits.items() if name not in self.limited_by
        )
        return f"{head} (threads=auto; limited by {reasons}" + (
            f"; also {others})" if others else ")"
        )


def _env_int(environ: Mapping[str, str], key: str) -> int | None:
    value = environ.get(key, "").strip()
    return int(value) if value.isdigit() and int(value) > 0 else None


def _launcher_limits(launcher: Mapping[str, Any] | None, cpus: int) -> dict[str, int]:
    """What a Hydra launcher config (the ``hydra.launcher`` node, as a mapping) gives each job."""
    if not launcher:
        return {}
    target = str(launcher.get("_target_", "")).lower()
    if "joblib" in target:
        n_jobs = launcher.get("n_jobs")
        if isinstance(n_jobs, int) and not isinstance(n_jobs, bool) and n_jobs != 0:
            # joblib's convention: -1 is one job per CPU, -2 all but one, …
            jobs = n_jobs if n_jobs > 0 else max(machine_cpus() + 1 + n_jobs, 1)
            return {f"joblib n_jobs={n_jobs}": max(cpus // jobs, 1)}
    if "submitit" in target:
        per_task = launcher.get("cpus_per_task")
        if isinstance(per_task, int) and not isinstance(per_task, bool) and per_task > 0:
            return {f"hydra.launcher.cpus_per_task={per_task}": per_task}
    return {}


def choose_threads(
    requested: int | str | None = AUTO,
    *,
    num_samples: int | None = None,
    launcher: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> ThreadChoice:
    """The math threads for a run of ``num_samples`` rollouts per batch (module docstring).

    Args:
        requested: ``'auto'`` (or None) to decide, or an integer >= 1 to use as it is.
        num_samples: the run's largest batch of rollouts per iteration, over all processes;
            None leaves the size out of the decision.
        launcher: the Hydra ``hydra.launcher`` node of a job, as a mapping (joblib's
            ``n_jobs``, submitit's ``cpus_per_task``); None outside Hydra.
        environ: the environment to read (default ``os.environ``).

    Returns:
        The choice, with every source read and those that limited it.

    Raises:
        ConfigError: ``requested`` is neither ``'auto'`` nor an integer >= 1.
    """
    requested = AUTO if requested is None else requested
    check_threads(requested)
    environ = os.environ if environ is None else environ
    limits: dict[str, int] = {}
    affinity, quota = affinity_cpus(), cgroup_cpus()
    cpus = affinity or machine_cpus()
    limits["CPUs usable" if affinity is None else "CPU affinity"] = cpus
    if quota is not None:
        limits[f"cgroup quota {quota:g} CPUs"] = max(math.floor(quota), 1)
    cpus = min(limits.values())
    limits["torch's default"] = torch_default_threads()  # physical cores: no hyperthreads
    for key in ("OMP_NUM_THREADS", "SLURM_CPUS_PER_TASK"):
        value = _env_int(environ, key)
        if value is not None:
            limits[f"{key}={value}"] = value
    local = _env_int(environ, "LOCAL_WORLD_SIZE")
    if local is not None and local > 1:
        limits[f"torchrun LOCAL_WORLD_SIZE={local}"] = max(cpus // local, 1)
    limits.update(_launcher_limits(launcher, cpus))
    given = min(limits.values())  # the CPUs the process may use and the job was given
    load = load_average()
    if load is not None:
        free = machine_cpus() - load
        limits[f"load {load:.2f} on {machine_cpus()} CPUs"] = max(round(free), 1)
    if num_samples is not None:
        world = _env_int(environ, "WORLD_SIZE") or 1
        share = math.ceil(num_samples / world)
        name = f"N = {share} per process" if world > 1 else f"N = {share}"
        limits[name] = max(share // SAMPLES_PER_THREAD, 1)
    if requested != AUTO:
        usable = {"CPUs usable": cpus}
        return ThreadChoice(requested, requested, requested, usable, ("threads setting",))
    threads = min(limits.values())
    limited_by = tuple(name for name, n in limits.items() if n == threads)
    # One intra-op thread, and more CPUs given: helpers for the Gram products (with two or
    # more intra-op threads the products are split over those already). The load does not
    # limit them: a helper that the load keeps off the cores costs little (the caller takes
    # back a share no helper has started), where a second intra-op thread costs 3× and more
    # (docs/performance.md, "Helper threads for the dual").
    helpers = min(given - 1, MAX_HELPERS) if threads == 1 else 0
    return ThreadChoice(threads, threads, AUTO, limits, limited_by, helpers)


_applied: dict[str, Any] = {"logged": None, "interop": None}


def apply_threads(
    requested: int | str | None = AUTO,
    *,
    num_samples: int | None = None,
    launcher: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> ThreadChoice:
    """`choose_threads`, then set torch's threads to the choice and log it (once per choice).

    Call it before the run's first parallel op: torch fixes its inter-op threads then, so
    they are set only by the first call of a process (later calls leave them and say so).
    Arguments as `choose_threads`.
    """
    choice = choose_threads(requested, num_samples=num_samples, launcher=launcher, environ=environ)
    torch.set_num_threads(choice.threads)
    set_helper_threads(choice.helpers)
    if _applied["interop"] is None:
        try:
            torch.set_num_interop_threads(choice.interop)
            _applied["interop"] = choice.interop
        except RuntimeError:  # already set, or inter-op work has started: torch keeps its own
            _applied["interop"] = torch.get_num_interop_threads()
    if _applied["interop"] != choice.interop:
        choice = ThreadChoice(
            choice.threads,
            _applied["interop"],
            choice.requested,
            choice.limits,
            choice.limited_by,
            choice.helpers,
        )
    line = choice.describe()
    if line != _applied["logged"]:
        log.info(line)
        _applied["logged"] = line
    return choice


# ----------------------------------------------------------------------------- helpers

# Below this many values (problems × columns × samples) a product is not split: handing a
# share to a helper and waiting for it costs 0.1-0.2 ms on a 2-core VM. A default
# iteration's Gram products (16 columns, 800 samples) gained 1.1-1.6× from 24 problems on
# and lost at 8 and 16 (0.8-1.0×; docs/performance.md, "Helper threads for the dual").
MIN_SPLIT_VALUES = 2**18

_helpers: dict[str, Any] = {"count": 0, "pool": None, "pid": None}
# Held while the pool is started or replaced: threads of the user's own that solve duals at
# once then share one pool (else each could start one, and all but the last would leak).
_helpers_lock = threading.Lock()


def _after_fork_in_child() -> None:
    global _helpers_lock
    _helpers_lock = threading.Lock()  # another thread of the parent may have held it


if hasattr(os, "register_at_fork"):  # not on Windows, which does not fork
    os.register_at_fork(after_in_child=_after_fork_in_child)


def set_helper_threads(count: int) -> None:
    """Let `split_batch` use ``count`` helper threads (0: none, the default).

    `apply_threads` sets it from its choice; library code that never calls it runs on the
    caller's thread alone. The threads are started on first use (and again in a forked
    child, which inherits none). They are meant beside one intra-op thread, as
    `apply_threads` starts them: beside more, each helper's share runs on that many threads
    as well.

    Raises:
        ValueError: ``count`` is not an integer >= 0.
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise ValueError(f"helper threads must be an integer >= 0, got {count!r}")
    with _helpers_lock:
        if count == _helpers["count"]:
            return
        pool, own = _helpers["pool"], _helpers["pid"] == os.getpid()
        _helpers.update(count=count, pool=None, pid=None)
    if pool is not None and own:  # a forked child's copy holds no threads
        pool.shutdown(wait=True)  # the shares it is running finish first


def helper_threads() -> int:
    """The helper threads `split_batch` uses (`set_helper_threads`)."""
    return _helpers["count"]


def _pool() -> ThreadPoolExecutor | None:
    """The helper threads' pool (`set_helper_threads`), started in this process on first use;
    None while the setting is 0 (another thread may have changed it)."""
    with _helpers_lock:
        if _helpers["count"] == 0:
            return None
        if _helpers["pool"] is None or _helpers["pid"] != os.getpid():
            # torch.get_num_threads in each new thread applies torch's thread setting there
            # before its first op (else MKL's first product in it may use every core).
            pool = ThreadPoolExecutor(
                max_workers=_helpers["count"],
                thread_name_prefix="pireps-helper",
                initializer=torch.get_num_threads,
            )
            _helpers.update(pool=pool, pid=os.getpid())
        return _helpers["pool"]


def _submit(pool: ThreadPoolExecutor | None, fn: Callable[..., None], *args: Any) -> Future | None:
    """``pool.submit(fn, *args)``, or None where there is no pool (the helpers were set to 0
    since the shares were counted) or it takes no work (shut down, or so is the interpreter)."""
    if pool is None:
        return None
    try:
        return pool.submit(fn, *args)
    except RuntimeError:
        return None


def split_batch(
    fn: Callable[[slice, int], None],
    batch: int,
    values: int,
    *,
    max_shares: int | None = None,
    min_rows: int = 1,
) -> None:
    """``fn(rows, share)`` over the rows 0 … batch − 1, in shares between the caller
    (``share`` 0) and the helper threads (1, 2, …) where there are any and the work pays for
    it, else as ``fn(slice(0, batch), 0)``.

    ``fn`` must write each row's results where no other share writes (e.g. into ``out=``
    slices of one buffer, or a scratch buffer of its ``share``'s own) and compute each row
    as it would in one call. Autograd's and inference mode's settings are the caller's in
    every share. A share that no helper has started when the caller is done with its own
    (a helper the load keeps off the cores) is taken back and done by the caller. Returns
    when every share is done; an error in one is raised after all have finished (the
    caller's own first).

    Args:
        fn: takes a slice of the rows and the share's index.
        batch: the rows.
        values: the size of the work (the values ``fn`` reads), against `MIN_SPLIT_VALUES`.
        max_shares: at most this many shares (e.g. the scratch buffers ``fn`` has).
        min_rows: at least this many rows in every share.
    """
    shares = min(_helpers["count"] + 1, batch // max(min_rows, 1))
    if max_shares is not None:
        shares = min(shares, max_shares)
    if shares < 2 or values < MIN_SPLIT_VALUES:
        fn(slice(0, batch), 0)
        return
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

    def helper(rows: slice, index: int) -> None:
        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            fn(rows, index)

    bounds = [batch * i // shares for i in range(shares + 1)]
    pool = _pool()
    pending, mine = [], [(slice(bounds[0], bounds[1]), 0)]
    for i in range(1, shares):
        rows = slice(bounds[i], bounds[i + 1])
        future = _submit(pool, helper, rows, i)
        if future is None:  # no helper takes it: the caller's
            mine.append((rows, i))
        else:
            pending.append((future, rows, i))
    try:
        for rows, index in mine:
            fn(rows, index)
        for future, rows, index in pending:
            if future.cancel():  # not started yet: the caller does it
                fn(rows, index)
    finally:
        for future, _, _ in pending:
            future.cancel()  # after an error: what has not started is not needed
        errors = [f.exception() for f, _, _ in pending if not f.cancelled()]  # waits for all
    for error in errors:
        if error is not None:
            raise error


def config_samples(config: Mapping[str, Any]) -> int | None:
    """The largest batch of rollouts per iteration that a composed run config names: the
    algorithm's ``num_samples`` or a nested algorithm's (model-based PI-REPS' virtual ones)."""
    algorithm = config.get("algorithm")
    if not isinstance(algorithm, Mapping):
        return None
    found = [algorithm.get("num_samples")]
    found += [v.get("num_samples") for v in algorithm.values() if isinstance(v, Mapping)]
    sizes = [n for n in found if isinstance(n, int) and not isinstance(n, bool) and n > 0]
    return max(sizes) if sizes else None


def algorithm_samples(algorithm: Any) -> int | None:
    """The largest batch of rollouts per iteration of an algorithm object: its ``num_samples``
    or its inner PI-REPS' (model-based PI-REPS' virtual rollouts)."""
    sizes = [getattr(algorithm, "num_samples", None)]
    sizes.append(getattr(getattr(algorithm, "pireps", None), "num_samples", None))
    sizes = [n for n in sizes if isinstance(n, int) and not isinstance(n, bool) and n > 0]
    return max(sizes) if sizes else None


def apply_config_threads(
    config: Mapping[str, Any], *, launcher: Mapping[str, Any] | None = None
) -> ThreadChoice:
    """`apply_threads` for a composed run config: its ``threads`` key and `config_samples`."""
    return apply_threads(
        config.get("threads", AUTO), num_samples=config_samples(config), launcher=launcher
    )
