"""A run on disk: where it stands (`RunState`), its checkpoint and its metrics.json.

The checkpoint holds everything the next iteration depends on: the policy, the iteration,
the training and evaluation generators' states, the algorithm state
(`pireps_torch.checkpoint.state_to_plain`), the history and the config. So a run restored
from it continues exactly where it was taken: on the same machine its final policy equals
the uninterrupted run's, bit for bit. Every file is written atomically (temp file, rename).
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    check_plain,
    class_path,
    load_checkpoint,
    save_checkpoint,
    state_from_plain,
    state_to_plain,
)
from pireps_torch.describe import DescriptionError, describe
from pireps_torch.logger import flatten_config
from pireps_torch.policies.base import Policy
from pireps_torch.tasks.base import Task
from pireps_torch.validation import ConfigError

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
)


@dataclass
class RunState:
    """Where a run stands after ``iteration``: everything the next iteration depends on.

    Attributes:
        iteration: iterations completed (0: none yet).
        algorithm_state: what ``algorithm.update`` threads from one iteration to the next.
        train_gen: draws the training rollouts.
        eval_gen: draws the evaluation rollouts (its own stream, so evaluating changes
            nothing in training).
        history: one row of metrics per logged iteration, ``{"iteration": i, …}``.
        resumed_from: the iteration each earlier resume started from.
        elapsed_s: wall time of the earlier sessions of this run.
        checkpoint_iteration: the iteration of the checkpoint in the output directory that
            this run wrote (None: none yet); not stored, it is where the file is.
    """

    iteration: int
    algorithm_state: Any
    train_gen: torch.Generator
    eval_gen: torch.Generator
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from: list[int] = field(default_factory=list)
    elapsed_s: float = 0.0
    checkpoint_iteration: int | None = None


def _generator(seed: int, device: torch.device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


def fresh_state(
    *,
    output_dir: Path,
    algorithm: Algorithm,
    seed: int,
    device: torch.device,
    config: dict[str, Any],
) -> RunState:
    """The start of a new run, after checking that it can be checkpointed.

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
    return RunState(0, state, _generator(seed, device), _generator(seed + EVAL_SEED_OFFSET, device))


def restored_state(
    path: Path,
    *,
    output_dir: Path,
    policy: Policy,
    algorithm: Algorithm,
    device: torch.device,
    config: dict[str, Any],
    iterations: int,
) -> RunState:
    """Put the policy, generators and algorithm state back as they were at checkpoint ``path``.

    Loads the checkpoint's policy state into ``policy``.

    Raises:
        ConfigError: the checkpoint is unreadable or unsafe, holds another policy class,
            was made with other settings (except `RESUMABLE_KEYS`), is past ``iterations``,
            or continuing it in ``output_dir`` would overwrite another run's checkpoint.
    """
    try:
        payload = load_checkpoint(path)
    except CheckpointError as err:
        raise ConfigError(f"resume: {err}") from err
    missing = [k for k in ("rng", "algorithm_state", "history") if k not in payload]
    if missing:
        raise ConfigError(
            f"resume: {path} lacks {missing}; a Trainer that resumes did not write it"
        )
    if payload["policy_class"] != class_path(policy):
        raise ConfigError(
            f"resume: {path} holds a {payload['policy_class']}, "
            f"this run's policy is a {class_path(policy)}"
        )
    if config and payload.get("config"):
        changed = config_differences(payload["config"], config)
        if changed:
            raise ConfigError(
                f"resume: {path} was made with other settings ({'; '.join(changed)}); "
                f"a resumed run may change only {', '.join(RESUMABLE_KEYS)}"
            )
    iteration = int(payload["iteration"])
    if iteration > iterations:
        raise ConfigError(f"iterations={iterations} but {path} is already at iteration {iteration}")
    try:
        policy.load_state_dict(payload["policy_state"])
    except (RuntimeError, KeyError) as err:
        raise ConfigError(
            f"resume: the policy state in {path} does not fit this policy: {err}"
        ) from err
    state = state_from_plain(algorithm.init_state(), payload["algorithm_state"], device=device)
    train_gen, eval_gen = _generator(0, device), _generator(0, device)
    train_gen.set_state(payload["rng"]["train"])
    eval_gen.set_state(payload["rng"]["eval"])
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
        train_gen,
        eval_gen,
        history=list(payload["history"]),
        resumed_from=[*payload.get("resumed_from", []), iteration],
        elapsed_s=float(payload.get("elapsed_s", 0.0)),
        checkpoint_iteration=iteration if in_place else None,
    )


def save_run(
    path: Path,
    *,
    state: RunState,
    policy: Policy,
    config: dict[str, Any],
    elapsed_s: float,
    task: Task | None = None,
    algorithm: Algorithm | None = None,
) -> None:
    """Write the checkpoint of ``state`` (atomically: a crash keeps the previous one).

    Args:
        elapsed_s: wall time of the whole run so far, all sessions.
        task, algorithm: stored as their descriptions (`_descriptions`), so the file says
            what the policy was trained on and with.
    """
    extra = {
        "config": config,
        "rng": {"train": state.train_gen.get_state(), "eval": state.eval_gen.get_state()},
        "algorithm_state": state_to_plain(state.algorithm_state),
        "history": state.history,
        "resumed_from": state.resumed_from,
        "elapsed_s": elapsed_s,
        **_descriptions(task=task, algorithm=algorithm),
    }
    save_checkpoint(path, policy=policy, iteration=state.iteration, extra=extra)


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
    """Settings (flattened keys) that differ between two configs, except `RESUMABLE_KEYS`."""
    old, new = flatten_config(saved), flatten_config(current)
    keys = sorted((set(old) | set(new)) - set(RESUMABLE_KEYS))
    pairs = [(k, old.get(k, "(unset)"), new.get(k, "(unset)")) for k in keys]
    return [f"{k}: {a!r} -> {b!r}" for k, a, b in pairs if a != b]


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
    tmp = path.with_suffix(path.suffix + ".tmp")
    payload = {**summary, "final": latest_evaluation(history), "history": history}
    with open(tmp, "w") as f:
        json.dump(_finite(payload), f, indent=1)
    os.replace(tmp, path)
    return path


def _finite(obj: Any) -> Any:
    """JSON has no NaN/Inf: write them as strings so the file stays valid."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj
