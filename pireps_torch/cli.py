"""Command line: ``pireps-train`` / ``python -m pireps_torch.cli`` (Hydra).

Hydra composes ``conf/`` (task, algorithm, policy, experiment groups) and this module
instantiates the components and hands them to the plain-Python `Trainer`.

Before Hydra creates a run directory, the `ValidateConfig` callback (``hydra.callbacks`` in
``conf/config.yaml``) builds every part of the run, and of every job of a multirun, and stops
with exit code 2 on the first bad value: nothing is written for a config that cannot run.
Any exception a check raises, of whatever type, ends there as exit code 2 (Hydra itself
would only warn and run on). After the checks the callback locks the run directory
(`pireps_torch.training.resources.hold_directory`): a directory another run holds, or one
that is not writable, is refused before Hydra writes ``.hydra/``.
Exit codes: 0 done, 2 invalid configuration (a value, the resume point, a busy or unwritable
directory, not enough memory), 3 training failed on a numerical fault or a full disk (the
last good checkpoint is kept), 4 a data-parallel run lost a process (likewise), 130
interrupted (Ctrl-C; ``resume=<run dir>`` continues). In a multirun a failing job raises
instead, so Hydra records it and goes on with the other jobs.

Data-parallel runs (docs/parallel.md): under ``torchrun --nproc_per_node=P pireps-train …``,
or as the tasks of a SLURM step (the submitit launcher with ``tasks_per_node``/``nodes``), the
P processes join one ``torch.distributed`` group (`pireps_torch.launch`) and train one run
together (`Trainer(group=ProcessGroup())`). Process 0 decides the run directory (its
``hydra.run.dir``, timestamp included) and sends it to the others before any of them writes;
only process 0 writes ``.hydra/``, the job log and the run's files. Every process checks the
config; when any refuses it, every process exits 2 before training starts. A process that
fails during training fails the run on every process (exit 3); one that is killed makes the
others fail in their next collective (exit 4) if torchrun has not stopped them first. The
last checkpoint is kept, and the same command with the same run directory (or
``resume=<run dir>``) finishes the run.
"""

from __future__ import annotations

import copy
import inspect
import itertools
import logging
import os
import re
import sys
from pathlib import Path
from typing import Any

import hydra
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import InstantiationException
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from hydra.utils import get_class, instantiate
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from pireps_torch.checkpoint import CheckpointError, checkpoint_file
from pireps_torch.compatibility import check_compatible
from pireps_torch.distributed import ProcessGroup
from pireps_torch.launch import (
    LaunchEnvironment,
    join_process_group,
    launch_environment,
    leave_process_group,
)
from pireps_torch.startup import freeze_imported
from pireps_torch.tasks.base import resolve_dtype
from pireps_torch.threads import apply_config_threads, check_threads
from pireps_torch.training import ProgressCallback, Trainer, TrainingFailed
from pireps_torch.training.averaging import check_average_from
from pireps_torch.training.resources import directory_busy, hold_directory
from pireps_torch.validation import (
    ConfigError,
    check_bool,
    check_device,
    check_int_at_least,
    check_positive_int,
)

log = logging.getLogger("pireps_torch")

RESUME_AUTO = "auto"
# The value of hydra.sweeper._target_ that names Hydra's default sweeper (a config string; no
# private module is imported).
BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"


def _check_resume(value: Any) -> None:
    if value is not None and not (isinstance(value, str) and value):
        raise ConfigError(f"resume must be null, 'auto' or a run directory, got {value!r}")


def _check_shards(value: Any) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ConfigError(f"shards must be null or an integer >= 1, got {value!r}")


TOP_LEVEL_CHECKS = {
    "iterations": lambda v: check_positive_int("iterations", v),
    "eval_every": lambda v: check_positive_int("eval_every", v),
    "eval_samples": lambda v: check_int_at_least("eval_samples", v, 1),
    "checkpoint_every": lambda v: check_positive_int("checkpoint_every", v),
    "seed": lambda v: check_int_at_least("seed", v, 0),
    "progress": lambda v: check_bool("progress", v),
    "resume": _check_resume,
    "threads": check_threads,
    "shards": _check_shards,
}


def _run_dir(resume: Any, default: str) -> str:
    """``hydra.run.dir``: the run being continued (``resume=<run dir>``), else ``default``."""
    if isinstance(resume, str) and resume not in ("", RESUME_AUTO):
        return resume
    return default


def _rank_zero(value: Any) -> Any:
    """``value`` in process 0 of a data-parallel run (and in a single process), else None:
    ``hydra.output_subdir`` is ``.hydra`` for process 0 only."""
    try:
        rank = launch_environment().rank
    except ConfigError:  # refused later, with its message, by ValidateConfig
        rank = 0
    return value if rank == 0 else None


OmegaConf.register_new_resolver("pireps_run_dir", _run_dir, replace=True)
OmegaConf.register_new_resolver("pireps_rank_zero", _rank_zero, replace=True)


def _build(group: str, node: DictConfig, **kwargs: Any) -> Any:
    """Instantiate one config group; a bad value becomes a ConfigError naming ``group.key``."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as err:
        # A nested part (e.g. algorithm.pireps) failed: name its key and class, not the outer's.
        nested = re.search(r"\nfull_key: ([\w.]+)\s*$", str(err))
        if nested and nested.group(1).startswith(f"{group}."):
            node = OmegaConf.select(node, nested.group(1)[len(group) + 1 :])
            group = nested.group(1)
        cause = err.__cause__
        if isinstance(cause, TypeError):
            raise ConfigError(_explain_type_error(group, node, cause)) from cause
        if isinstance(cause, ValueError):
            raise ConfigError(f"{group}.{cause}") from cause
        if isinstance(cause, ImportError):
            last = str(cause).strip().splitlines()[-1]
            raise ConfigError(
                f"{group}._target_={node._target_!r} cannot be imported: {last}"
            ) from cause
        raise ConfigError(f"{group}: {cause or err}") from err


def _explain_type_error(group: str, node: DictConfig, err: TypeError) -> str:
    """``unexpected keyword argument 'x'`` → ``group.x is not a setting of …; allowed: …``."""
    try:
        params = inspect.signature(get_class(node._target_)).parameters
    except (ImportError, ValueError, TypeError):  # not importable, not a class: Python's words
        return f"{group}: {err}"
    named = [p for p in params.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    allowed = ", ".join(p.name for p in named if p.name != "self")
    unexpected = re.search(r"unexpected keyword argument '(\w+)'", str(err))
    if unexpected:
        return (
            f"{group}.{unexpected.group(1)} is not a setting of {node._target_}; allowed: {allowed}"
        )
    missing = re.findall(r"'(\w+)'", str(err)) if "missing" in str(err) else []
    if missing:
        return f"{group}.{missing[0]} is required by {node._target_} and not set"
    return f"{group}: {err}"


def build(cfg: DictConfig) -> dict[str, Any]:
    """Check the top-level values and instantiate task, policy and algorithm (cheap, no I/O).

    Raises:
        ConfigError: naming the key, the value and what is allowed.
    """
    for key, check in TOP_LEVEL_CHECKS.items():
        check(cfg.get(key))
    check_average_from(cfg.get("average_from"), cfg.iterations)
    try:
        resolve_dtype(cfg.dtype)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    check_device("device", cfg.device)
    for group in ("task", "policy"):  # a group may be given its own dtype or device
        if cfg[group].get("device") is not None:
            check_device(f"{group}.device", cfg[group].device)
        if cfg[group].get("dtype") is not None:
            try:
                resolve_dtype(cfg[group].dtype)
            except ValueError as err:
                raise ConfigError(f"{group}.{err}") from err
    task = _build("task", cfg.task)
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    for key, value in dims.items():
        given = cfg.policy.get(key)
        if given is not None and given != value:
            raise ConfigError(
                f"policy.{key}={given!r} does not fit the task, whose {key} is {value}; "
                f"leave policy.{key} unset, the policy takes it from the task"
            )
    policy = _build("policy", cfg.policy, **dims)
    algorithm = _build("algorithm", cfg.algorithm)
    check_compatible(task=task, policy=policy, algorithm=algorithm)
    return {"task": task, "policy": policy, "algorithm": algorithm}


def resume_point(cfg: DictConfig, output_dir: Path) -> Path | None:
    """The checkpoint this run continues: ``resume=<run dir>``'s; with ``resume=auto`` the
    output directory's own, if it holds one (a requeued cluster job, a repeated command);
    with ``resume=null`` none.
    """
    resume = cfg.get("resume")
    if resume is None:
        return None
    if resume == RESUME_AUTO:
        own = output_dir / "checkpoint.pt"
        return own if own.exists() else None
    path = Path(resume)
    if not path.exists():
        raise ConfigError(f"resume={resume!r}: no such run directory or checkpoint")
    point = checkpoint_file(path)
    if not point.is_file():
        raise ConfigError(
            f"resume={resume!r}: {point} does not exist (that run wrote no checkpoint)"
        )
    return point


def make_trainer(
    cfg: DictConfig,
    output_dir: str | Path,
    *,
    group: ProcessGroup | None = None,
    device: str | None = None,
) -> Trainer:
    """The `Trainer` a composed config describes, writing to ``output_dir``.

    Args:
        cfg: the composed config (without the ``hydra`` node).
        output_dir: the run directory.
        group: this process's group in a data-parallel run (None: one process).
        device: this process's device when it is not ``cfg.device`` (``cuda:LOCAL_RANK``
            for ``device=cuda``); the run's config keeps ``cfg.device``.
    """
    output_dir = Path(output_dir)
    config = OmegaConf.to_container(cfg, resolve=True)
    # S is the checkpoint's to check (a run may resume with any P that divides it)
    shards = config.pop("shards", None)
    if device is not None and device != cfg.device:
        cfg = copy.deepcopy(cfg)
        with open_dict(cfg):
            cfg.device = device
    parallel: dict[str, Any] = {} if group is None else {"group": group}
    if shards is not None:
        parallel["shards"] = shards
    return Trainer(
        **build(cfg),
        output_dir=output_dir,
        iterations=cfg.iterations,
        eval_every=cfg.eval_every,
        eval_samples=cfg.eval_samples,
        checkpoint_every=cfg.checkpoint_every,
        seed=cfg.seed,
        average_from=cfg.get("average_from"),
        config=config,
        resume_from=resume_point(cfg, output_dir),
        **parallel,
    )


def validate(cfg: DictConfig, output_dir: str | Path | None = None) -> None:
    """Every check a run makes before it writes anything; with ``output_dir``, also the
    resume point (or that a fresh run would not overwrite a checkpoint there).

    Raises:
        ConfigError: the first bad value.
    """
    if output_dir is None:
        build(cfg)
    else:
        make_trainer(cfg, output_dir).check()


def _join(cfg: DictConfig, env: LaunchEnvironment) -> tuple[ProcessGroup | None, str | None]:
    """This process's group in a data-parallel run and its device (``cuda`` →
    ``cuda:LOCAL_RANK``); (None, None) in a single process. Under torchrun the group exists
    already (`ValidateConfig`); a SLURM task joins here."""
    if not env.distributed:
        return None, None
    device = join_process_group(env, str(check_device("device", cfg.device)))
    return ProcessGroup(), device


def run(cfg: DictConfig) -> dict[str, Any]:
    """Build everything from a composed config and train; returns the run summary."""
    apply_config_threads(cfg, launcher=HydraConfig.get().launcher)  # before any torch work
    output_dir = HydraConfig.get().runtime.output_dir
    resume = cfg.get("resume")
    if HydraConfig.get().mode == RunMode.MULTIRUN and resume not in (None, RESUME_AUTO):
        raise ConfigError(_MULTIRUN_RESUME.format(resume))
    group, device = _join(cfg, launch_environment())
    writer = group is None or group.rank == 0
    trainer = make_trainer(cfg, output_dir, group=group, device=device)
    progress = ProgressCallback(total=cfg.iterations, enabled=cfg.progress and writer)
    try:
        summary = trainer.run(callback=progress)
    finally:
        progress.close()
    if not writer:
        return summary
    resumed = summary["resumed_from"]
    if not resumed:
        first = f"finished {cfg.iterations} iterations in {summary['wall_time_s']:.1f} s"
    elif resumed[-1] == cfg.iterations:
        first = f"nothing to do: the run was already complete at iteration {cfg.iterations}"
    else:
        first = (
            f"finished iterations {resumed[-1] + 1}–{cfg.iterations} (resumed from iteration "
            f"{resumed[-1]}) in {summary['wall_time_s']:.1f} s"
        )
    lines = [first]
    lines += [
        f"  {k}: {v:.6g}" for k, v in summary["final"].items() if not k.startswith("eval/time")
    ]
    lines += [
        f"  outputs: {output_dir} (metrics.json, checkpoint.pt)",
        f"  tensorboard --logdir {summary['tensorboard_dir']}",
    ]
    print("\n".join(lines))
    return summary


_PARALLEL_MULTIRUN = (
    "a multirun cannot be one data-parallel run: start the sweep without torchrun, with a "
    "launcher whose jobs are data-parallel (hydra/launcher=slurm with tasks_per_node > 1)"
)
_MULTIRUN_RESUME = (
    "resume={!r} continues one run and cannot be swept; in a multirun leave resume=auto "
    "(each job continues its own directory when it holds a checkpoint) and repeat the command "
    "with the same hydra.sweep.dir"
)


def _job_config(config: DictConfig) -> DictConfig:
    """The config a job sees: without the ``hydra`` node (as Hydra's run_job makes it)."""
    job = copy.deepcopy(config)
    with open_dict(job):
        job.pop("hydra", None)
    return job


def _refuse(where: str, message: str) -> None:
    print(f"invalid configuration{where}: {message}", file=sys.stderr)
    sys.exit(2)


def _refusal(config: DictConfig, output_dir: Path | None, *, hold: bool = False) -> str | None:
    """Validate; the one-line reason of the first failure, or None when the config can run.

    With ``hold``, ``output_dir`` is first checked to be free of another run, and after a
    successful validation created and locked for this process (`hold_directory`), so that
    nothing (not even Hydra's ``.hydra/``) is written into a directory that is busy, not
    writable, or whose config is bad.
    """
    try:
        if hold and output_dir is not None:
            busy = directory_busy(output_dir)
            if busy:
                raise ConfigError(busy)
        validate(_job_config(config), output_dir)
        if hold and output_dir is not None:
            hold_directory(output_dir)
    except (ConfigError, CheckpointError) as err:
        return str(err)
    except Exception as err:  # noqa: BLE001 - any failure of a check is exit 2, never a warning
        what = f"{output_dir}" if output_dir is not None else "config"
        return f"{what}: {type(err).__name__}: {err}"
    return None


def _validate_or_exit(
    config: DictConfig, output_dir: Path | None, where: str = "", *, hold: bool = False
) -> None:
    """`_refusal`, and on a failure print it in one line and exit 2 (Hydra would only warn)."""
    reason = _refusal(config, output_dir, hold=hold)
    if reason is not None:
        _refuse(where, reason)


def _refuse_together(where: str, message: str, *, quiet: bool = False) -> None:
    """Exit 2 at once after the group agreed to: a process that lingers in the interpreter's
    shutdown would be stopped by torchrun (SIGTERM) once the first one has exited 2."""
    if not quiet:
        print(f"invalid configuration{where}: {message}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(2)


def _share_text(text: str, env: LaunchEnvironment) -> str:
    """Process 0's ``text`` on every process of the group (UTF-8 bytes in two broadcasts)."""
    import torch
    import torch.distributed as dist

    data = torch.tensor(list(text.encode()), dtype=torch.uint8)
    size = torch.tensor([data.numel()], dtype=torch.int64)
    dist.broadcast(size, src=0)
    if env.rank != 0:
        data = torch.empty(int(size), dtype=torch.uint8)
    dist.broadcast(data, src=0)
    return bytes(data.tolist()).decode()


def _any_refused(refused: bool) -> bool:
    """Whether any process of the group refused (one all-reduce of a flag)."""
    import torch
    import torch.distributed as dist

    flag = torch.tensor([int(refused)], dtype=torch.int64)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())


def _start_parallel_run(config: DictConfig, env: LaunchEnvironment) -> None:
    """Before a data-parallel run's first write: every process validates, process 0's run
    directory becomes every process's, and all go on only if none refused (else all exit 2).

    Process 0 checks the config in full (resume point, memory, that no other run holds the
    directory) and locks the directory; the others check the values (the files are process
    0's to check and write). Exit 2 on every process, without waiting on a collective, for
    what every process finds alike: a bad device, more processes than GPUs.
    """
    where = f" (process {env.rank} of {env.world_size})"
    try:
        device = str(check_device("device", OmegaConf.select(config, "device")))
        join_process_group(env, device)
    except ConfigError as err:
        _refuse(where, str(err))
    run_dir = ""
    if env.rank == 0:
        try:
            run_dir = str(OmegaConf.select(config, "hydra.run.dir"))
        except Exception as err:  # noqa: BLE001 - an interpolation that does not resolve
            print(
                f"invalid configuration: hydra.run.dir: {type(err).__name__}: {err}",
                file=sys.stderr,
            )
    run_dir = _share_text(run_dir, env)
    if not run_dir:
        _refuse_together(where, "process 0 could not resolve hydra.run.dir", quiet=env.rank == 0)
    with read_write(config.hydra), open_dict(config.hydra):
        config.hydra.run.dir = run_dir
    # process 0: the full check and the lock; the others: the values (the files are 0's)
    own_dir = Path(run_dir) if env.rank == 0 else None
    shards = OmegaConf.select(config, "shards")
    reason = None
    if isinstance(shards, int) and shards % env.world_size != 0:
        reason = (
            f"shards={shards} cannot be split among {env.world_size} processes: give a "
            f"multiple of {env.world_size}, or null (one shard per process)"
        )
    reason = reason or _refusal(config, own_dir, hold=own_dir is not None)
    if _any_refused(reason is not None):
        _refuse_together(where, reason or "refused by another process")


def _sweep_jobs(config: DictConfig) -> list[list[str]] | None:
    """Every job's overrides of a basic-sweeper multirun (None for other sweepers, and for a
    sweep the basic sweeper cannot run).

    The cartesian product of the swept values, in the order the basic sweeper runs them
    (a key given twice keeps its first place and its last value), made with the public
    override parser: Hydra has no public call that expands a sweep.
    """
    if OmegaConf.select(config, "hydra.sweeper._target_") != BASIC_SWEEPER:
        return None
    params = OmegaConf.select(config, "hydra.sweeper.params") or {}
    arguments = [f"{k}={v}" for k, v in params.items()] + list(config.hydra.overrides.task)
    parser = OverridesParser.create(config_loader=GlobalHydra.instance().config_loader())
    choices: dict[str, list[str]] = {}
    for override in parser.parse_overrides(arguments):
        key = override.get_key_element()
        if not override.is_sweep_override():
            choices[key] = [f"{key}={override.get_value_element_as_str()}"]
        elif override.is_discrete_sweep():
            choices[key] = [f"{key}={value}" for value in override.sweep_string_iterator()]
        else:  # interval(): the basic sweeper refuses it itself when the multirun starts
            return None
    return [list(job) for job in itertools.product(*choices.values())]


def _environment_or_exit() -> LaunchEnvironment:
    try:
        return launch_environment()
    except ConfigError as err:
        _refuse("", str(err))


class ValidateConfig(Callback):
    """Hydra callback: validate before Hydra creates any directory (exit code 2 if bad).

    A single run is checked in full, resume point included, before its run directory
    exists. A multirun with the basic sweeper composes and checks every job before the
    first one starts, naming the job that fails; with another sweeper, the base config.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        env = _environment_or_exit()
        if env.distributed:
            try:
                _start_parallel_run(config, env)
            except Exception as err:  # noqa: BLE001 - Hydra would only warn and run on
                # a collective failed: another process died before the run began
                print(
                    f"the data-parallel run could not start: {type(err).__name__}: {err}",
                    file=sys.stderr,
                    flush=True,
                )
                os._exit(4)
            return
        try:
            output_dir = Path(str(OmegaConf.select(config, "hydra.run.dir")))
        except Exception as err:  # noqa: BLE001 - an interpolation that does not resolve
            _refuse("", f"hydra.run.dir: {type(err).__name__}: {err}")
        _validate_or_exit(config, output_dir, hold=True)

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        """Processes other than 0 of a data-parallel run log to the console only: the job
        log file is process 0's."""
        if _environment_or_exit().rank == 0:
            return
        for logger in [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]:
            for handler in list(getattr(logger, "handlers", [])):
                if isinstance(handler, logging.FileHandler):
                    logger.removeHandler(handler)
                    handler.close()

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        if _environment_or_exit().distributed:
            _refuse("", _PARALLEL_MULTIRUN)
        try:
            self._check_sweep(config)
        except Exception as err:  # noqa: BLE001 - composing a job failed: exit 2, not a warning
            _refuse("", f"the sweep: {type(err).__name__}: {err}")

    def _check_sweep(self, config: DictConfig) -> None:
        resume = OmegaConf.select(config, "resume")
        if resume not in (None, RESUME_AUTO):
            print(f"invalid configuration: {_MULTIRUN_RESUME.format(resume)}", file=sys.stderr)
            sys.exit(2)
        jobs = _sweep_jobs(config)
        if jobs is None:
            _validate_or_exit(config, None)
            return
        loader = GlobalHydra.instance().config_loader()
        shared = set.intersection(*(set(job) for job in jobs)) if jobs else set()
        for number, overrides in enumerate(jobs):
            job = loader.load_sweep_config(config, overrides)
            swept = " ".join(o for o in overrides if o not in shared)
            _validate_or_exit(job, None, f" in job {number} ({swept})")


@hydra.main(version_base="1.3", config_path="pkg://pireps_torch.conf", config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    multirun = HydraConfig.get().mode == RunMode.MULTIRUN
    try:
        run(cfg)
    except ConfigError as err:
        log.error("invalid configuration: %s", err)
        if multirun:  # let Hydra record this job as failed and go on with the others
            raise
        sys.exit(2)
    except TrainingFailed as err:
        log.error("training failed: %s", err)
        if multirun:
            raise
        sys.exit(3)
    except KeyboardInterrupt:
        output_dir = HydraConfig.get().runtime.output_dir
        log.error("interrupted; the last checkpoint is kept: continue with resume=%s", output_dir)
        if multirun:
            raise
        sys.exit(130)
    except Exception as err:
        if multirun or not _in_group():
            raise
        output_dir = HydraConfig.get().runtime.output_dir
        log.error(
            "the data-parallel run failed: %s: %s; the last checkpoint is kept: continue "
            "with resume=%s",
            type(err).__name__,
            err,
            output_dir,
        )
        sys.exit(4)
    leave_process_group()


def _in_group() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized()


def main() -> None:
    """Console-script entry point (``pireps-train``).

    The process is the CLI's, so the imported modules are frozen out of the garbage
    collector's sight for the rest of it (`pireps_torch.startup.freeze_imported`).
    """
    freeze_imported()
    _hydra_main()


if __name__ == "__main__":
    main()
