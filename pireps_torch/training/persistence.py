"""A run on disk: where it stands (`RunState`), its checkpoint and its metrics.json.

The checkpoint holds everything the next iteration depends on: the policy, the iteration,
the training and evaluation generators' states (one per sample shard, of every process of
a data-parallel run, `pireps_torch.distributed`), the algorithm state
(`pireps_torch.checkpoint.state_to_plain`), the history and the config. So a run restored
from it continues exactly where it was taken: on the same machine its final policy equals
the uninterrupted run's, bit for bit. Every file is written atomically (temp file, rename).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.checkpoint import (
    AVERAGE_KEY,
    CHECKPOINT_NAME,
    CheckpointError,
    check_finite_number,
    check_plain,
    check_policy_state,
    class_path,
    load_checkpoint,
    save_checkpoint,
    state_from_plain,
    state_to_plain,
    write_atomically,
)
from pireps_torch.describe import DescriptionError, describe
from pireps_torch.distributed import (
    LOCAL,
    SampleGroup,
    gather_samples,
    local_shards,
    shard_generators,
)
from pireps_torch.logger import flatten_config
from pireps_torch.policies.base import Policy
from pireps_torch.tasks.base import Task
from pireps_torch.training.averaging import PolicyAverage
from pireps_torch.validation import ConfigError, is_finite

log = logging.getLogger(__name__)

METRICS_NAME = "metrics.json"
# Evaluation draws from its own stream, far from any training seed's.
EVAL_SEED_OFFSET = 1_000_003
# Settings a resumed run may change: none of them touches the training stream.
RESUMABLE_KEYS = (
    "iterations",
    "eval_every",
    "eval_samples",
    "checkpoint_every",
    "progress",
    "resume",
    "threads",  # math threads: another count reorders float sums, the run goes on
)


@dataclass
class RunState:
    """Where a run stands after ``iteration``: everything the next iteration depends on.

    Attributes:
        iteration: iterations completed (0: none yet).
        algorithm_state: what ``algorithm.update`` threads from one iteration to the next.
        train_gens: draw the training rollouts: this process's shard generators
            (`pireps_torch.distributed.shard_generators`; one in a plain run).
        eval_gens: draw the evaluation rollouts likewise (their own streams, so
            evaluating changes nothing in training).
        shards: S, the number of shards the samples are drawn in (all processes).
        history: one row of metrics per logged iteration, ``{"iteration": i, …}``.
        resumed_from: the iteration each earlier resume started from.
        elapsed_s: wall time of the earlier processes of this run.
        checkpoint_iteration: the iteration of the checkpoint in the output directory that
            this run wrote (None: none yet); not stored, it is where the file is.
    """

    iteration: int
    algorithm_state: Any
    train_gens: list[torch.Generator]
    eval_gens: list[torch.Generator]
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from: list[int] = field(default_factory=list)
    elapsed_s: float = 0.0
    checkpoint_iteration: int | None = None
    shards: int = 1

    @property
    def train_gen(self) -> torch.Generator:
        """The training generator of a run drawn in one shard."""
        return _single(self.train_gens, "train_gens")

    @property
    def eval_gen(self) -> torch.Generator:
        """The evaluation generator of a run drawn in one shard."""
        return _single(self.eval_gens, "eval_gens")


def _single(generators: list[torch.Generator], name: str) -> torch.Generator:
    if len(generators) != 1:
        raise AttributeError(
            f"this process draws {len(generators)} shards: use RunState.{name}, one per shard"
        )
    return generators[0]


def _generator(seed: int, device: torch.device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


def fresh_state(
    *,
    output_dir: Path,
    algorithm: Algorithm,
    seed: int,
    device: torch.device,
    config: dict[str, Any],
    shards: int = 1,
    group: SampleGroup = LOCAL,
) -> RunState:
    """The start of a new run, after checking that it can be checkpointed.

    Args:
        shards: S; this process gets the generators of its shards (`shard_generators`),
            seeded from ``seed`` (training) and ``seed + EVAL_SEED_OFFSET`` (evaluation).

    Raises:
        ConfigError: ``output_dir`` already holds a checkpoint (it is never overwritten).
        CheckpointError: the algorithm state or the config is not plain values.
    """
    if (output_dir / CHECKPOINT_NAME).exists():
        raise ConfigError(
            f"{output_dir} already holds {CHECKPOINT_NAME} of an earlier run; resume it "
            "(resume=<run dir>, or resume=auto on the command line) or choose another "
            "output directory"
        )
    state = algorithm.init_state()
    state_to_plain(state)  # a state the checkpoint cannot hold fails now, not at iteration k
    check_plain(config, "config")
    return RunState(
        0,
        state,
        shard_generators(seed, shards, group, device),
        shard_generators(seed + EVAL_SEED_OFFSET, shards, group, device),
        shards=shards,
    )


def restored_state(
    path: Path,
    *,
    output_dir: Path,
    policy: Policy,
    algorithm: Algorithm,
    device: torch.device,
    config: dict[str, Any],
    iterations: int,
    shards: int | None = None,
    group: SampleGroup = LOCAL,
    average: PolicyAverage | None = None,
) -> RunState:
    """Put the policy, generators and algorithm state back as they were at checkpoint ``path``.

    Loads the checkpoint's policy state into ``policy``. Every process of ``group`` reads
    the file and takes the generators of its own shards; the run continues with the
    checkpoint's S shards on any number of processes that divides S (the same samples).

    Args:
        shards: None takes the checkpoint's S; a number must equal it.
        average: the run's running mean of the policy (``average_from``), restored from
            the checkpoint's; None for a run that does not average.

    Raises:
        ConfigError: the checkpoint is unreadable or unsafe, holds another policy class,
            was made with other settings (except `RESUMABLE_KEYS`), is past ``iterations``,
            or continuing it in ``output_dir`` would overwrite another run's checkpoint.
    """
    try:
        payload = load_checkpoint(path)
        return _restore(
            path,
            payload,
            output_dir=output_dir,
            policy=policy,
            algorithm=algorithm,
            device=device,
            config=config,
            iterations=iterations,
            shards=shards,
            group=group,
            average=average,
        )
    except CheckpointError as err:
        raise ConfigError(f"resume: {err}") from err


def _restore(
    path: Path,
    payload: dict[str, Any],
    *,
    output_dir: Path,
    policy: Policy,
    algorithm: Algorithm,
    device: torch.device,
    config: dict[str, Any],
    iterations: int,
    shards: int | None,
    group: SampleGroup,
    average: PolicyAverage | None = None,
) -> RunState:
    """`restored_state` after the file is read: every field checked before any is used."""
    where = f"checkpoint {path}"
    missing = [k for k in ("rng", "algorithm_state", "history") if k not in payload]
    if missing:
        raise CheckpointError(f"{where} lacks {missing}; a Trainer that resumes did not write it")
    if payload["policy_class"] != class_path(policy):
        raise CheckpointError(
            f"{where} holds a {payload['policy_class']}, this run's policy is a {class_path(policy)}"
        )
    if config:
        saved = payload.get("config")
        if not isinstance(saved, Mapping):
            raise CheckpointError(
                f"{where}: config must be the settings the run was made with (a dict), got "
                f"{'nothing' if saved is None else type(saved).__name__}; without it the "
                "settings cannot be compared"
            )
        changed = config_differences(saved, config)
        if changed:
            raise CheckpointError(
                f"{where} was made with other settings ({'; '.join(changed)}); "
                f"a resumed run may change only {', '.join(RESUMABLE_KEYS)}"
            )
    iteration = payload["iteration"]
    if iteration > iterations:
        raise ConfigError(f"iterations={iterations} but {path} is already at iteration {iteration}")
    history = _checked_history(where, payload["history"], iteration)
    resumed_from = payload.get("resumed_from", [])
    if not isinstance(resumed_from, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) and 0 <= i <= iteration for i in resumed_from
    ):
        raise CheckpointError(f"{where}: resumed_from must be a list of iterations <= {iteration}")
    elapsed = payload.get("elapsed_s", 0.0)
    check_finite_number(elapsed, f"{where}: elapsed_s", at_least=0.0)
    check_policy_state(path, policy, payload["policy_state"])
    rng = payload["rng"]
    if not isinstance(rng, Mapping) or set(rng) != {"train", "eval"}:
        raise CheckpointError(f"{where}: rng must hold the 'train' and 'eval' generator states")
    saved_shards = payload.get("shards", 1)
    if isinstance(saved_shards, bool) or not isinstance(saved_shards, int) or saved_shards < 1:
        raise CheckpointError(f"{where}: shards must be an integer >= 1, got {saved_shards!r}")
    if shards is not None and shards != saved_shards:
        raise ConfigError(
            f"{where} drew its samples in {saved_shards} shard(s); shards={shards} would draw "
            f"others: leave shards unset (or {saved_shards}) to continue it"
        )
    try:
        mine = local_shards(saved_shards, group)
    except ValueError as err:
        raise ConfigError(
            f"{where} drew its samples in {saved_shards} shard(s), which {group.size} processes "
            f"cannot share ({err}); resume it with a number of processes that divides "
            f"{saved_shards}"
        ) from err
    generators = {}
    for name in ("train", "eval"):
        states = rng[name]
        if saved_shards > 1:
            if not isinstance(states, torch.Tensor) or states.ndim != 2:
                raise CheckpointError(
                    f"{where}: rng[{name!r}] must hold one generator state per shard, "
                    f"({saved_shards}, size), got "
                    f"{tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__}"
                )
            if states.shape[0] != saved_shards:
                raise CheckpointError(
                    f"{where}: rng[{name!r}] holds {states.shape[0]} generator states, "
                    f"shards is {saved_shards}"
                )
            states = [states[s].clone() for s in mine]  # own storage: set_state reads it whole
        else:
            states = [states]
        generators[name] = [_generator(0, device) for _ in states]
        for gen, state in zip(generators[name], states, strict=True):
            _set_generator_state(where, name, gen, state)
    try:
        state = state_from_plain(algorithm.init_state(), payload["algorithm_state"], device=device)
    except Exception as err:  # a malformed state may fail any constructor it is fed to
        raise CheckpointError(
            f"{where}: algorithm_state cannot be restored for {class_path(algorithm)}: "
            f"{type(err).__name__}: {err}"
        ) from err
    _check_finite_tensors(f"{where}: algorithm_state", payload["algorithm_state"])
    try:
        policy.load_state_dict(payload["policy_state"])
    except (RuntimeError, KeyError, ValueError) as err:
        raise CheckpointError(f"{where}: the policy state does not fit this policy: {err}") from err
    if average is not None:
        average.restore(payload.get(AVERAGE_KEY), path=path, iteration=iteration)
    elif AVERAGE_KEY in payload:
        raise CheckpointError(
            f"{where} holds a running mean of the policy (average_from was set); continue it "
            "with the same average_from"
        )
    own = output_dir / CHECKPOINT_NAME
    in_place = path.resolve() == own.resolve()
    if not in_place and own.exists():
        raise ConfigError(
            f"{output_dir} already holds {CHECKPOINT_NAME} of another run; continuing "
            f"{path} there would overwrite it: choose another output directory"
        )
    return RunState(
        iteration,
        state,
        generators["train"],
        generators["eval"],
        history=history,
        resumed_from=[*resumed_from, iteration],
        elapsed_s=float(elapsed),
        checkpoint_iteration=iteration if in_place else None,
        shards=saved_shards,
    )


def _checked_history(where: str, history: Any, iteration: int) -> list[dict[str, float]]:
    """The history, if it is rows ``{"iteration": i, "group/name": number, …}`` for
    i = 0 … ``iteration`` in order."""
    if not isinstance(history, list) or not all(isinstance(row, Mapping) for row in history):
        raise CheckpointError(f"{where}: history must be a list of rows (dicts)")
    steps = [row.get("iteration") for row in history]
    if steps != list(range(iteration + 1)):
        raise CheckpointError(
            f"{where}: history must have one row per iteration 0 … {iteration} in order, "
            f"has iterations {steps[:3]}…{steps[-3:]} ({len(steps)} rows)"
        )
    for row in history:
        for key, value in row.items():
            if (
                not isinstance(key, str)
                or isinstance(value, bool)
                or not isinstance(value, (int, float))
            ):
                raise CheckpointError(
                    f"{where}: history row {row.get('iteration')}: {key!r} must be a number, got {value!r}"
                )
    return [dict(row) for row in history]


def _set_generator_state(where: str, name: str, gen: torch.Generator, state: Any) -> None:
    """``gen.set_state(state)`` for a state of the generator's own kind (a uint8 tensor of its size)."""
    expected = gen.get_state()
    if not (
        isinstance(state, torch.Tensor)
        and state.dtype == torch.uint8
        and state.shape == expected.shape
    ):
        got = (
            f"{state.dtype} of shape {tuple(state.shape)}"
            if isinstance(state, torch.Tensor)
            else type(state).__name__
        )
        raise CheckpointError(
            f"{where}: rng[{name!r}] must be a generator state (uint8 of shape "
            f"{tuple(expected.shape)}), got {got}"
        )
    try:
        gen.set_state(state.cpu() if gen.device.type == "cpu" else state)
    except (RuntimeError, ValueError, TypeError) as err:
        raise CheckpointError(
            f"{where}: rng[{name!r}] is not a valid generator state: {err}"
        ) from err


def _check_finite_tensors(where: str, plain: Any) -> None:
    """No NaN/Inf in any floating tensor or float of a plain structure."""
    if isinstance(plain, torch.Tensor):
        if plain.is_floating_point() and not is_finite(plain):
            raise CheckpointError(f"{where} holds NaN/Inf")
    elif isinstance(plain, float) and not math.isfinite(plain):
        raise CheckpointError(f"{where} holds {plain}")
    elif isinstance(plain, Mapping):
        for key, value in plain.items():
            _check_finite_tensors(f"{where}[{key!r}]", value)
    elif isinstance(plain, (list, tuple)):
        for i, value in enumerate(plain):
            _check_finite_tensors(f"{where}[{i}]", value)


def save_run(
    path: Path,
    *,
    state: RunState,
    policy: Policy,
    config: dict[str, Any],
    elapsed_s: float,
    task: Task | None = None,
    algorithm: Algorithm | None = None,
    group: SampleGroup = LOCAL,
    average: PolicyAverage | None = None,
) -> None:
    """Write the checkpoint of ``state`` (atomically: a crash keeps the previous one).

    Args:
        elapsed_s: wall time of the whole run so far, all sessions.
        task, algorithm: stored as their descriptions (`_descriptions`), so the file says
            what the policy was trained on and with.
        group: every process calls this (the shard generators' states of all of them are
            gathered); process 0 alone writes the file.
        average: the run's running mean of the policy, stored once it holds an iterate.
    """
    rng = {"train": _generator_states(state.train_gens, state.shards, group)}
    rng["eval"] = _generator_states(state.eval_gens, state.shards, group)
    if group.rank != 0:
        return
    extra = {
        "config": config,
        "rng": rng,
        **({"shards": state.shards} if state.shards > 1 else {}),
        "algorithm_state": state_to_plain(state.algorithm_state),
        "history": state.history,
        "resumed_from": state.resumed_from,
        "elapsed_s": elapsed_s,
        **_descriptions(task=task, algorithm=algorithm),
    }
    if average is not None and average.count:
        extra[AVERAGE_KEY] = average.to_plain()
    save_checkpoint(path, policy=policy, iteration=state.iteration, extra=extra)


def _generator_states(
    generators: list[torch.Generator], shards: int, group: SampleGroup
) -> torch.Tensor:
    """The generator state of a one-shard run, or the (S, size) states of every shard of
    every process (gathered in shard order; every process must call it)."""
    if shards == 1:
        return generators[0].get_state()
    own = torch.stack([gen.get_state() for gen in generators])
    return gather_samples(group, own, dim=0).cpu()


def _descriptions(**parts: Any) -> dict[str, Any]:
    """``{"task": describe(task), "algorithm": describe(algorithm)}`` for the checkpoint.

    A part that cannot describe itself (a user's class without plain constructor
    arguments) is left out rather than stopping the run.
    """
    described = {}
    for name, part in parts.items():
        if part is None:
            continue
        try:
            described[name] = describe(part)
        except DescriptionError as err:
            log.debug("the checkpoint leaves out the %s: %s", name, err)
    return described


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """Settings (flattened keys) that differ between two configs, except `RESUMABLE_KEYS`.

    A key the saved config lacks matches a null one: options added since are off when null,
    so a checkpoint of an earlier release continues under today's defaults.
    """
    old, new = flatten_config(saved), flatten_config(current)
    keys = sorted((set(old) | set(new)) - set(RESUMABLE_KEYS))
    pairs = [(k, old.get(k, "(unset)"), new.get(k, "(unset)")) for k in keys]
    return [
        f"{k}: {a!r} -> {b!r}"
        for k, a, b in pairs
        if a != b and not (a == "(unset)" and b == "null")
    ]


def latest_evaluation(history: list[dict[str, float]]) -> dict[str, float]:
    """The latest evaluation in the history (``eval/…`` figures only)."""
    for row in reversed(history):
        figures = {k: v for k, v in row.items() if k.startswith("eval/")}
        if figures:
            return figures
    return {}


def write_summary(
    output_dir: Path, summary: dict[str, Any], history: list[dict[str, float]]
) -> Path:
    """Atomically write metrics.json: ``summary``, the latest evaluation as ``final``, the history."""
    path = output_dir / METRICS_NAME
    final = latest_evaluation(history) or summary.get("final", {})
    payload = {**summary, "final": final, "history": history}
    return write_atomically(path, json.dumps(_finite(payload), indent=1).encode())


def _finite(obj: Any) -> Any:
    """JSON has no NaN/Inf: write them as strings so the file stays valid."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj
