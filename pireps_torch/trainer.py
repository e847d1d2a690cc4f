"""The training loop: sample, update, evaluate, log, checkpoint, resume. No Hydra in here."""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    check_plain,
    checkpoint_file,
    class_path,
    load_checkpoint,
    save_checkpoint,
    state_from_plain,
    state_to_plain,
)
from pireps_torch.evaluation import evaluate
from pireps_torch.logger import RunLogger, flatten_config
from pireps_torch.policies.base import Policy
from pireps_torch.render import can_render, swing_up_image
from pireps_torch.rollout import Trajectories, rollout
from pireps_torch.tasks.base import Task
from pireps_torch.validation import ConfigError, check_int_at_least, check_positive_int

log = logging.getLogger(__name__)

# Evaluation draws from its own stream, far from any training seed's.
EVAL_SEED_OFFSET = 1_000_003
# The picture of the final policy draws from its own stream too.
RENDER_SEED_OFFSET = 2_000_003
# Settings a resumed run may change: none of them touches the training stream.
RESUMABLE_KEYS = (
    "iterations", "eval_every", "eval_samples", "checkpoint_every", "progress", "resume",
)

# Numerical faults that stop a run (RolloutDiverged is a FloatingPointError).
FAULTS = (FloatingPointError, torch.linalg.LinAlgError)

IterationCallback = Callable[[int, dict[str, float]], None]


class TrainingFailed(RuntimeError):
    """Training stopped on a numerical fault; the last good checkpoint is kept.

    Attributes:
        iteration: the iteration that failed.
        checkpoint_iteration: the iteration of the checkpoint on disk (None if none yet).
    """

    def __init__(self, message: str, *, iteration: int, checkpoint_iteration: int | None) -> None:
        super().__init__(message)
        self.iteration, self.checkpoint_iteration = iteration, checkpoint_iteration

    def __reduce__(self):  # picklable for process-based sweep launchers
        return (_training_failed, (str(self), self.iteration, self.checkpoint_iteration))


def _training_failed(message: str, iteration: int, checkpoint: int | None) -> TrainingFailed:
    return TrainingFailed(message, iteration=iteration, checkpoint_iteration=checkpoint)


def check_compatible(*, task: Task, policy: Policy, algorithm: Algorithm) -> None:
    """The parts fit together: the policy covers the task's horizon and dimensions, on the
    task's dtype and device, the algorithm has what the trainer calls, and an algorithm with
    a ``check_task(task)`` accepts the task.

    Raises:
        ConfigError: naming the mismatched settings.
    """
    for name in ("num_samples", "init_state", "update"):
        if not hasattr(algorithm, name):
            raise ConfigError(
                f"algorithm: {class_path(algorithm)} has no {name!r} (see the Algorithm protocol)"
            )
    for name in ("horizon", "state_dim", "action_dim"):
        have, want = getattr(policy, name, None), getattr(task, name)
        if have != want:
            raise ConfigError(
                f"policy.{name}={have!r} does not fit the task, whose {name} is {want}; "
                f"leave policy.{name} unset, the policy takes it from the task"
            )
    if hasattr(algorithm, "check_task"):
        algorithm.check_task(task)
    probe = task.initial_state(2, torch.Generator(task.noise_cov.device).manual_seed(0))
    tensors = [t for t in policy.state_dict().values() if torch.is_tensor(t) and t.is_floating_point()]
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


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """Settings (flattened keys) that differ between two configs, except `RESUMABLE_KEYS`."""
    old, new = flatten_config(saved), flatten_config(current)
    keys = sorted((set(old) | set(new)) - set(RESUMABLE_KEYS))
    pairs = [(k, old.get(k, "(unset)"), new.get(k, "(unset)")) for k in keys]
    return [f"{k}: {a!r} -> {b!r}" for k, a, b in pairs if a != b]


@dataclass
class _Position:
    """Everything the next iteration depends on: where the run stands after ``iteration``."""

    iteration: int
    state: Any
    train_gen: torch.Generator
    eval_gen: torch.Generator
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from: list[int] = field(default_factory=list)
    elapsed_s: float = 0.0


class Trainer:
    """Runs an algorithm on a task for a number of iterations and records everything.

    Each iteration: N rollouts of the current policy (N = ``algorithm.num_samples``, or
    ``algorithm.rollouts_at(iteration)`` where the algorithm defines it: model-based PI-REPS
    takes a larger first batch; ``train/samples`` counts the rollouts so far), the
    algorithm's update, and every
    ``eval_every`` iterations an evaluation of the mean policy on fresh noisy rollouts
    (ALGORITHM.md §5). Writes to ``output_dir``: TensorBoard events (``tb/``),
    ``metrics.json`` and ``checkpoint.pt``.

    Faults: a rollout with NaN/Inf states, rewards or log-ratios, an update that leaves a
    non-finite policy, or a linear-algebra failure stops the run in the iteration it happens
    with `TrainingFailed`; that iteration writes no checkpoint, so the one on disk is the last
    good one. Resume: the checkpoint holds the policy, the iteration, both generator states,
    the algorithm state (`pireps_torch.checkpoint.state_to_plain`), the history and the
    config, so a resumed run continues exactly where the checkpoint was taken: on the same
    machine its final policy equals the uninterrupted run's, bit for bit.

    Args:
        task: the control problem.
        policy: the policy to improve (updated in place).
        algorithm: e.g. `PIREPS`; needs ``num_samples``, ``init_state()`` and ``update(...)``.
        output_dir: where the run's files go.
        iterations: number of updates in all (a resumed run counts those already done).
        eval_every: evaluate every this many iterations (and at 0 and at the end).
        eval_samples: rollouts per evaluation.
        checkpoint_every: write the checkpoint every this many iterations (and at the end).
        seed: seeds the training stream; evaluation uses seed + 1_000_003.
        policy_kwargs: how to rebuild the policy from the checkpoint (plain values).
        config: the resolved configuration, stored in metrics.json and the checkpoint; on
            resume it must equal the checkpoint's except for `RESUMABLE_KEYS`.
        resume_from: a run directory (or its checkpoint file) to continue. The same
            directory as ``output_dir`` continues the run in place (TensorBoard hides what an
            earlier session logged after the checkpoint); another one starts a new directory
            that inherits the history. None starts afresh, and refuses an ``output_dir`` that
            already holds a checkpoint rather than overwrite it.
    """

    def __init__(
        self,
        *,
        task: Task,
        policy: Policy,
        algorithm: Algorithm,
        output_dir: str | os.PathLike,
        iterations: int = 100,
        eval_every: int = 10,
        eval_samples: int = 1000,
        checkpoint_every: int = 10,
        seed: int = 0,
        policy_kwargs: dict[str, Any] | None = None,
        config: dict[str, Any] | None = None,
        resume_from: str | os.PathLike | None = None,
    ) -> None:
        check_positive_int("iterations", iterations)
        check_positive_int("eval_every", eval_every)
        check_int_at_least("eval_samples", eval_samples, 1)
        check_positive_int("checkpoint_every", checkpoint_every)
        check_int_at_least("seed", seed, 0)
        check_compatible(task=task, policy=policy, algorithm=algorithm)
        self.task, self.policy, self.algorithm = task, policy, algorithm
        self.output_dir = Path(output_dir)
        self.iterations, self.eval_every, self.eval_samples = iterations, eval_every, eval_samples
        self.checkpoint_every, self.seed = checkpoint_every, seed
        self.policy_kwargs = dict(policy_kwargs or {})
        self.config = dict(config or {})
        self.resume_from = None if resume_from is None else checkpoint_file(resume_from)
        self._checkpoint_iteration: int | None = None

    @property
    def checkpoint_path(self) -> Path:
        return self.output_dir / CHECKPOINT_NAME

    def _generator(self, seed: int) -> torch.Generator:
        return torch.Generator(device=self.task.noise_cov.device).manual_seed(seed)

    # ---- where a run starts: afresh, or from a checkpoint --------------------------------

    def _fresh(self) -> _Position:
        if self.checkpoint_path.exists():
            raise ConfigError(
                f"{self.output_dir} already holds {CHECKPOINT_NAME} of an earlier run; resume it "
                "(resume=<run dir>, or resume=auto on the command line) or choose another "
                "output directory"
            )
        state = self.algorithm.init_state()
        state_to_plain(state)  # a state the checkpoint cannot hold fails now, not at iteration k
        check_plain(self.config, "config")
        train_gen = self._generator(self.seed)
        return _Position(0, state, train_gen, self._generator(self.seed + EVAL_SEED_OFFSET))

    def _restore(self, path: Path) -> _Position:
        """Put the policy, generators and algorithm state back as they were at the checkpoint."""
        try:
            payload = load_checkpoint(path)
        except CheckpointError as err:
            raise ConfigError(f"resume: {err}") from err
        missing = [k for k in ("rng", "algorithm_state", "history") if k not in payload]
        if missing:
            raise ConfigError(f"resume: {path} lacks {missing}; a Trainer that resumes did not write it")
        if payload["policy_class"] != class_path(self.policy):
            raise ConfigError(
                f"resume: {path} holds a {payload['policy_class']}, "
                f"this run's policy is a {class_path(self.policy)}"
            )
        if self.config and payload.get("config"):
            changed = config_differences(payload["config"], self.config)
            if changed:
                raise ConfigError(
                    f"resume: {path} was made with other settings ({'; '.join(changed)}); "
                    f"a resumed run may change only {', '.join(RESUMABLE_KEYS)}"
                )
        iteration = int(payload["iteration"])
        if iteration > self.iterations:
            raise ConfigError(
                f"iterations={self.iterations} but {path} is already at iteration {iteration}"
            )
        try:
            self.policy.load_state_dict(payload["policy_state"])
        except (RuntimeError, KeyError) as err:
            raise ConfigError(f"resume: the policy state in {path} does not fit this policy: {err}") from err
        state = state_from_plain(
            self.algorithm.init_state(), payload["algorithm_state"], device=self.task.noise_cov.device
        )
        train_gen, eval_gen = self._generator(self.seed), self._generator(self.seed)
        train_gen.set_state(payload["rng"]["train"])
        eval_gen.set_state(payload["rng"]["eval"])
        in_place = path.resolve() == self.checkpoint_path.resolve()
        if not in_place and self.checkpoint_path.exists():
            raise ConfigError(
                f"{self.output_dir} already holds {CHECKPOINT_NAME} of another run; continuing "
                f"{path} there would overwrite it: choose another output directory"
            )
        self._checkpoint_iteration = iteration if in_place else None
        return _Position(
            iteration, state, train_gen, eval_gen, history=list(payload["history"]),
            resumed_from=[*payload.get("resumed_from", []), iteration],
            elapsed_s=float(payload.get("elapsed_s", 0.0)),
        )

    def check(self) -> None:
        """Every check `run` makes before it writes anything: the resume point (readable,
        same settings, same policy class, not past ``iterations``), or, for a fresh run, that
        ``output_dir`` holds no checkpoint to overwrite and the algorithm state can be stored.
        Resuming loads the checkpoint's policy state into the policy.

        Raises:
            ConfigError: naming what does not fit.
        """
        if self.resume_from is None:
            self._fresh()
        else:
            self._restore(self.resume_from)

    # ---- one iteration, with its fault checks ----------------------------------------------

    def _evaluate(self, generator: torch.Generator) -> dict[str, float]:
        start = time.perf_counter()
        figures = evaluate(self.task, self.policy, self.eval_samples, generator=generator)
        bad = {k: v for k, v in figures.items() if not math.isfinite(v)}
        if bad:
            raise FloatingPointError(f"the evaluation's figures are not finite: {bad}")
        metrics = {f"eval/{k}": v for k, v in figures.items()}
        metrics["time/eval"] = time.perf_counter() - start
        return metrics

    def _failure(self, iteration: int, stage: str, err: BaseException) -> TrainingFailed:
        if self._checkpoint_iteration is None:
            kept = f"no checkpoint had been written yet (checkpoint_every={self.checkpoint_every})"
        else:
            kept = (
                f"the last good checkpoint, of iteration {self._checkpoint_iteration}, "
                f"is kept in {self.checkpoint_path}"
            )
        return TrainingFailed(
            f"iteration {iteration} failed in the {stage}: {str(err).rstrip('.')}; {kept}",
            iteration=iteration, checkpoint_iteration=self._checkpoint_iteration,
        )

    def _rollouts_at(self, iteration: int) -> int:
        """Real rollouts at ``iteration``: ``algorithm.rollouts_at(iteration)`` where the
        algorithm defines it (model-based PI-REPS: a larger first batch), else ``num_samples``."""
        per_iteration = getattr(self.algorithm, "rollouts_at", None)
        return self.algorithm.num_samples if per_iteration is None else int(per_iteration(iteration))

    def _iteration(self, iteration: int, pos: _Position) -> dict[str, float]:
        """Rollouts, update and (when due) evaluation; advances ``pos`` only when all are sound."""
        num_samples = self._rollouts_at(iteration)
        stage = "rollout"
        try:
            t0 = time.perf_counter()
            traj = rollout(self.task, self.policy, num_samples, generator=pos.train_gen)
            _check_finite_batch(traj)
            t1 = time.perf_counter()
            stage = "update"
            state, update_metrics = self.algorithm.update(self.task, self.policy, traj, pos.state)
            _check_finite_policy(self.policy)
            metrics = {
                "train/return": float(traj.returns().mean()),
                "train/pi_objective": float(traj.pi_objective(self.task.temperature).mean()),
                # rollouts of the task (the real system) so far: iteration × N, or the sum
                # of rollouts_at (a pure function of the iteration, so resume stays exact)
                "train/samples": float(sum(self._rollouts_at(i) for i in range(1, iteration + 1))),
                **update_metrics,
                "time/rollout": t1 - t0,
            }
            if iteration % self.eval_every == 0 or iteration == self.iterations:
                stage = "evaluation"
                metrics.update(self._evaluate(pos.eval_gen))
        except FAULTS as err:
            raise self._failure(iteration, stage, err) from err
        metrics["time/iteration"] = time.perf_counter() - t0
        pos.iteration, pos.state = iteration, state
        return metrics

    def _checkpoint(
        self, pos: _Position, logger: RunLogger, summary: dict[str, Any], elapsed: float
    ) -> None:
        logger.flush()  # TensorBoard holds every step the checkpoint covers
        save_checkpoint(
            self.checkpoint_path, policy=self.policy, policy_kwargs=self.policy_kwargs,
            iteration=pos.iteration,
            extra={
                "config": self.config,
                "rng": {"train": pos.train_gen.get_state(), "eval": pos.eval_gen.get_state()},
                "algorithm_state": state_to_plain(pos.state),
                "history": logger.history,
                "resumed_from": pos.resumed_from,
                "elapsed_s": pos.elapsed_s + elapsed,
            },
        )
        self._checkpoint_iteration = pos.iteration
        summary.update(iteration=pos.iteration, checkpoint_iteration=pos.iteration)
        logger.write_json("metrics.json", {**summary, "final": _final_eval(logger.history)})

    # ---- the loop ---------------------------------------------------------------------------

    def run(self, callback: IterationCallback | None = None) -> dict[str, Any]:
        """Train (or continue); returns the summary (final evaluation, wall time, files).

        Every check (the resume point, the config, the algorithm state) comes before
        anything is written.

        Args:
            callback: called as ``callback(iteration, metrics)`` after every iteration
                (the command line uses it for the progress bar).

        Raises:
            TrainingFailed: a numerical fault; metrics.json says at which iteration.
            ConfigError: the resume point does not fit this run, or a fresh run would
                overwrite a checkpoint.
        """
        pos = self._fresh() if self.resume_from is None else self._restore(self.resume_from)
        resumed = self.resume_from is not None
        in_place = resumed and self.resume_from.parent.resolve() == self.output_dir.resolve()
        self.output_dir.mkdir(parents=True, exist_ok=True)
        logger = RunLogger(
            log_dir=self.output_dir, history=pos.history,
            purge_step=pos.iteration + 1 if in_place else None,
        )
        if resumed:
            log.info("resuming %s from iteration %d", self.resume_from, pos.iteration)
            if not in_place:
                logger.replay()
        start = time.perf_counter()
        summary: dict[str, Any] = {
            "config": self.config, "status": "running", "iterations": self.iterations,
            "iteration": pos.iteration, "checkpoint_iteration": self._checkpoint_iteration,
            "resumed_from": pos.resumed_from,
        }
        try:
            if pos.iteration == 0:
                try:
                    metrics = self._evaluate(pos.eval_gen)
                except FAULTS as err:
                    raise self._failure(0, "evaluation", err) from err
                logger.log(0, {**metrics, "train/samples": 0.0})
                self._log_hparams(logger, metrics)
                logger.write_json("metrics.json", {**summary, "final": _final_eval(logger.history)})
            for iteration in range(pos.iteration + 1, self.iterations + 1):
                metrics = self._iteration(iteration, pos)
                logger.log(iteration, metrics)
                summary["iteration"] = iteration
                if iteration % self.checkpoint_every == 0 or iteration == self.iterations:
                    self._checkpoint(pos, logger, summary, time.perf_counter() - start)
                if callback is not None:
                    callback(iteration, metrics)
            if self._checkpoint_iteration != self.iterations:  # resumed at the end already
                self._checkpoint(pos, logger, summary, time.perf_counter() - start)
            if can_render(self.task):  # the swing-up of the final policy, as in Fig. 2 and 6
                image = swing_up_image(
                    self.task, self.policy, generator=self._generator(self.seed + RENDER_SEED_OFFSET)
                )
                logger.log_image("eval/swing_up", image, self.iterations)
            summary["status"] = "completed"
        except TrainingFailed as err:
            summary.update(status="failed", failed_iteration=err.iteration, error=str(err))
            raise
        except (KeyboardInterrupt, SystemExit) as err:  # Ctrl-C, or a cluster's requeue signal
            summary.update(status="interrupted", error=f"{type(err).__name__}: {err}")
            raise
        except BaseException as err:
            summary.update(status="failed", error=f"{type(err).__name__}: {err}")
            raise
        finally:
            wall = time.perf_counter() - start
            summary.update(
                wall_time_s=wall, wall_time_total_s=pos.elapsed_s + wall,
                final=_final_eval(logger.history), checkpoint_iteration=self._checkpoint_iteration,
                output_dir=str(self.output_dir), tensorboard_dir=str(logger.tensorboard_dir),
            )
            logger.write_json("metrics.json", summary)
            logger.close()
        return summary

    def _log_hparams(self, logger: RunLogger, first_eval: dict[str, float]) -> None:
        hparams = flatten_config(self.config) if self.config else {
            "seed": self.seed, "num_samples": self.algorithm.num_samples,
        }
        hparams = {k: v for k, v in hparams.items() if k.split(".")[0] not in RESUMABLE_KEYS}
        hparams["iterations"] = self.iterations
        tags = [k for k in first_eval if k.startswith("eval/")]
        logger.log_hparams(hparams, [*tags, "train/return", "train/pi_objective"])


def _final_eval(history: list[dict[str, float]]) -> dict[str, float]:
    """The latest evaluation in the history (``eval/…`` figures only)."""
    for row in reversed(history):
        figures = {k: v for k, v in row.items() if k.startswith("eval/")}
        if figures:
            return figures
    return {}


def _check_finite_batch(traj: Trajectories) -> None:
    """Rewards and log-ratios of finite states can still overflow; the dual must not see them."""
    for name in ("rewards", "log_ratio", "controls"):
        values = getattr(traj, name)
        if not torch.isfinite(values).all():
            finite = torch.isfinite(values).reshape(values.shape[0], values.shape[1], -1)
            bad = ~finite.all(-1)  # (T, N)
            step = int(bad.any(-1).nonzero()[0])
            raise FloatingPointError(
                f"the rollout's {name} are NaN/Inf first at step {step} "
                f"({int(bad[step].sum())} of {traj.num_samples} samples)"
            )


def _check_finite_policy(policy: Policy) -> None:
    bad = {
        name: int((~torch.isfinite(value)).sum())
        for name, value in policy.state_dict().items()
        if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all()
    }
    if bad:
        parts = ", ".join(f"{name}: {count} non-finite" for name, count in bad.items())
        raise FloatingPointError(f"the update left a non-finite policy ({parts})")
