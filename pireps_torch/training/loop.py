"""The training loop: sample, update, record, and the hooks around them. No Hydra in here.

One PI-REPS iteration, in the order it runs (`Trainer._iteration`):

1. N rollouts of the current policy from the training stream (`pireps_torch.rollout`),
   checked for NaN/Inf;
2. ``algorithm.update(task, policy, trajectories, state)``: for PI-REPS the dual's weights
   and the weighted ML fit of the policy (``algorithms/pireps.py``), checked for a
   non-finite policy;
3. the callbacks' ``on_update_end``: the evaluation when due (`EvaluationCallback`);
4. the row is logged (TensorBoard, the history);
5. the callbacks' ``on_iteration_end``: the checkpoint when due (`CheckpointCallback`),
   the progress bar, the caller's own.

Where a run starts and how it is stored is `pireps_torch.training.persistence`; what happens
around the loop is `pireps_torch.training.callbacks`.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.checkpoint import CHECKPOINT_NAME, checkpoint_file, is_disk_full
from pireps_torch.compatibility import check_compatible
from pireps_torch.logger import RunLogger
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import rollout
from pireps_torch.tasks.base import Task
from pireps_torch.training import persistence
from pireps_torch.training.callbacks import (
    Callback,
    IterationFunction,
    as_callback,
    default_callbacks,
)
from pireps_torch.training.faults import (
    FAULTS,
    TrainingFailed,
    check_finite_batch,
    check_finite_policy,
)
from pireps_torch.training.persistence import RunState
from pireps_torch.training.resources import (
    check_memory,
    directory_busy,
    hold_directory,
    release_directory,
)
from pireps_torch.validation import ConfigError, check_int_at_least, check_positive_int

log = logging.getLogger(__name__)


class Trainer:
    """Runs an algorithm on a task for a number of iterations and records everything.

    Each iteration: N rollouts of the current policy (N = ``algorithm.rollouts_at(iteration)``;
    ``train/samples`` counts the rollouts so far), the algorithm's update, then the callbacks:
    every ``eval_every`` iterations an evaluation of the mean policy on fresh noisy rollouts
    (docs/algorithm.md §5), every ``checkpoint_every`` a checkpoint. Writes to ``output_dir``:
    TensorBoard events (``tb/``), ``metrics.json`` and ``checkpoint.pt``.

    Faults: a rollout with NaN/Inf states, rewards or log-ratios, an update that leaves a
    non-finite policy, or a linear-algebra failure stops the run in the iteration it happens
    with `TrainingFailed`; that iteration writes no checkpoint, so the one on disk is the last
    good one. Resume: the checkpoint holds all a run depends on
    (`pireps_torch.training.persistence`), so a resumed run ends with the uninterrupted run's
    policy, bit for bit, on the same machine.

    Args:
        task: the control problem.
        policy: the policy to improve (updated in place).
        algorithm: e.g. `PIREPS` (the `Algorithm` protocol).
        output_dir: where the run's files go.
        iterations: number of updates in all (a resumed run counts those already done).
        eval_every: evaluate every this many iterations (and at 0 and at the end).
        eval_samples: rollouts per evaluation.
        checkpoint_every: write the checkpoint every this many iterations (and at the end).
        seed: seeds the training stream; evaluation uses seed + 1_000_003.
        callbacks: more `Callback` objects (or functions ``f(iteration, metrics)``), run
            after the trainer's own (`default_callbacks`).
        config: the resolved configuration, stored in metrics.json and the checkpoint; on
            resume it must equal the checkpoint's except for `persistence.RESUMABLE_KEYS`.
        resume_from: a run directory (or its checkpoint file) to continue. The same
            directory as ``output_dir`` continues the run in place (TensorBoard hides what an
            earlier process logged after the checkpoint); another one starts a new directory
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
        callbacks: Iterable[Callback | IterationFunction] = (),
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
        self.iterations, self.checkpoint_every, self.seed = iterations, checkpoint_every, seed
        self.eval_samples = eval_samples
        self.callbacks = [
            *default_callbacks(
                eval_every=eval_every, eval_samples=eval_samples, checkpoint_every=checkpoint_every
            ),
            *(as_callback(c) for c in callbacks),
        ]
        self.config = dict(config or {})
        self.resume_from = None if resume_from is None else checkpoint_file(resume_from)
        # set by run(): where the run stands, its logger, its summary (metrics.json)
        self.state: RunState | None = None
        self.logger: RunLogger | None = None
        self.summary: dict[str, Any] = {}
        self._session_start = time.perf_counter()

    @property
    def checkpoint_path(self) -> Path:
        return self.output_dir / CHECKPOINT_NAME

    def _start(self) -> RunState:
        """The run's start: afresh, or restored from ``resume_from``."""
        device = self.task.noise_cov.device
        busy = directory_busy(self.output_dir)
        if busy:
            raise ConfigError(busy)
        check_memory(
            task=self.task,
            policy=self.policy,
            algorithm=self.algorithm,
            eval_samples=self.eval_samples,
            device=device,
        )
        if self.resume_from is None:
            return persistence.fresh_state(
                output_dir=self.output_dir,
                algorithm=self.algorithm,
                seed=self.seed,
                device=device,
                config=self.config,
            )
        return persistence.restored_state(
            self.resume_from,
            output_dir=self.output_dir,
            policy=self.policy,
            algorithm=self.algorithm,
            device=device,
            config=self.config,
            iterations=self.iterations,
        )

    def check(self) -> None:
        """Every check `run` makes before it writes anything: that no other run holds
        ``output_dir`` and one iteration fits in free memory (`resources`); the resume point
        (every field of the checkpoint, against this run's settings and policy), or, for a
        fresh run, that ``output_dir`` holds no checkpoint to overwrite and the algorithm
        state can be stored.
        Resuming loads the checkpoint's policy state into the policy.

        Raises:
            ConfigError: naming what does not fit.
        """
        self._start()

    # ---- the loop ---------------------------------------------------------------------------

    def run(self, callback: Callback | IterationFunction | None = None) -> dict[str, Any]:
        """Train (or continue); returns the summary (final evaluation, wall time, files).

        Every check (the resume point, the config, the algorithm state) comes before
        anything is written.

        Args:
            callback: one more callback for this run, after the others.

        Raises:
            TrainingFailed: a numerical fault; metrics.json says at which iteration.
            ConfigError: the resume point does not fit this run, or a fresh run would
                overwrite a checkpoint.
        """
        callbacks = [*self.callbacks, *([] if callback is None else [as_callback(callback)])]
        self.state = state = self._start()
        resumed = self.resume_from is not None
        in_place = resumed and self.resume_from.parent.resolve() == self.output_dir.resolve()
        hold_directory(self.output_dir)  # until the run ends; the OS drops it if killed
        try:
            self.logger = RunLogger(
                log_dir=self.output_dir, purge_step=state.iteration + 1 if in_place else None
            )
        except BaseException:
            release_directory(self.output_dir)
            raise
        if resumed:
            log.info("resuming %s from iteration %d", self.resume_from, state.iteration)
            if not in_place:
                self.logger.replay(state.history)
        self._session_start = time.perf_counter()
        self.summary = summary = {
            "config": self.config,
            "status": "running",
            "iterations": self.iterations,
            "iteration": state.iteration,
            "checkpoint_iteration": state.checkpoint_iteration,
            "resumed_from": state.resumed_from,
        }
        try:
            for cb in callbacks:
                cb.on_training_start(self)
            if state.iteration == 0:
                self._untrained_row(callbacks)
            for iteration in range(state.iteration + 1, self.iterations + 1):
                self._iteration(iteration, callbacks)
            for cb in callbacks:
                cb.on_training_end(self)
            summary["status"] = "completed"
        except OSError as err:  # disk full, a file system gone read-only, …
            failed = self.storage_failure(err)
            summary.update(status="failed", failed_iteration=failed.iteration, error=str(failed))
            raise failed from err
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
            try:
                self._close()
            finally:
                release_directory(self.output_dir)
        return summary

    def _untrained_row(self, callbacks: list[Callback]) -> None:
        """Row 0 of a fresh run: what the callbacks add (the untrained policy's evaluation)."""
        metrics: dict[str, float] = {}
        for cb in callbacks:
            cb.on_update_end(self, 0, metrics)
        metrics["train/samples"] = 0.0  # no rollouts yet
        self._log(0, metrics)
        self.write_summary()

    def _close(self) -> None:
        """However the run ends: wall times and files into the summary, metrics.json, the logger."""
        wall = time.perf_counter() - self._session_start
        self.summary.update(
            wall_time_s=wall,
            wall_time_total_s=self.state.elapsed_s + wall,
            final=persistence.latest_evaluation(self.state.history),
            checkpoint_iteration=self.state.checkpoint_iteration,
            output_dir=str(self.output_dir),
            tensorboard_dir=str(self.logger.tensorboard_dir),
        )
        try:
            self.write_summary()
        except OSError as err:  # a full disk: a short metrics.json may still fit
            try:
                self.summary["history_left_out"] = (
                    f"metrics.json could not be written in full ({err.strerror}); the history "
                    f"up to the checkpoint is in {CHECKPOINT_NAME}"
                )
                persistence.write_summary(self.output_dir, self.summary, [])
                log.error("metrics.json written without its history: %s", err)
            except OSError as err2:
                log.error("metrics.json could not be written: %s", err2)
        try:
            self.logger.close()
        except OSError as err:
            log.error("TensorBoard events could not be written: %s", err)

    def _iteration(self, iteration: int, callbacks: list[Callback]) -> None:
        """Rollouts, update, the callbacks; the state advances only when the update is sound."""
        state = self.state
        stage = "rollout"
        try:
            t0 = time.perf_counter()
            traj = rollout(
                self.task, self.policy, self._rollouts_at(iteration), generator=state.train_gen
            )
            check_finite_batch(traj)
            t1 = time.perf_counter()
            stage = "update"
            algorithm_state, update_metrics = self.algorithm.update(
                self.task, self.policy, traj, state.algorithm_state
            )
            check_finite_policy(self.policy)
        except FAULTS as err:
            raise self.failure(iteration, stage, err) from err
        state.iteration, state.algorithm_state = iteration, algorithm_state
        metrics = {
            "train/return": float(traj.returns().mean()),
            "train/pi_objective": float(traj.pi_objective(self.task.temperature).mean()),
            # rollouts of the task (the real system) so far: the sum of rollouts_at, a pure
            # function of the iteration, so resume stays exact
            "train/samples": float(sum(self._rollouts_at(i) for i in range(1, iteration + 1))),
            **update_metrics,
            "time/rollout": t1 - t0,
        }
        for cb in callbacks:
            cb.on_update_end(self, iteration, metrics)
        metrics["time/iteration"] = time.perf_counter() - t0
        self._log(iteration, metrics)
        self.summary["iteration"] = iteration
        for cb in callbacks:
            cb.on_iteration_end(self, iteration, metrics)

    def _rollouts_at(self, iteration: int) -> int:
        """Real rollouts at ``iteration`` (model-based PI-REPS: a larger first batch)."""
        return int(self.algorithm.rollouts_at(iteration))

    def _log(self, iteration: int, metrics: dict[str, float]) -> None:
        self.logger.log(iteration, metrics)
        self.state.history.append({"iteration": iteration, **metrics})

    # ---- what callbacks call ------------------------------------------------------------------

    def failure(self, iteration: int, stage: str, err: BaseException) -> TrainingFailed:
        """The `TrainingFailed` for a fault in ``stage`` of ``iteration``, naming the checkpoint kept."""
        kept_at = self.state.checkpoint_iteration
        if kept_at is None:
            kept = f"no checkpoint had been written yet (checkpoint_every={self.checkpoint_every})"
        else:
            kept = f"the last good checkpoint, of iteration {kept_at}, is kept in {self.checkpoint_path}"
        return TrainingFailed(
            f"iteration {iteration} failed in the {stage}: {str(err).rstrip('.')}; {kept}",
            iteration=iteration,
            checkpoint_iteration=kept_at,
        )

    def storage_failure(self, err: OSError) -> TrainingFailed:
        """The `TrainingFailed` for a write that failed (``disk full`` when it is)."""
        iteration = self.state.iteration  # the iteration whose files could not be written
        what = "disk full" if is_disk_full(err) else "a file could not be written"
        file = f" writing {err.filename}" if err.filename else ""
        kept_at = self.state.checkpoint_iteration
        if kept_at is None:
            kept = "no checkpoint had been written yet"
        else:
            kept = f"the last good checkpoint, of iteration {kept_at}, is kept in {self.checkpoint_path}"
        return TrainingFailed(
            f"{what}{file} ({err.strerror or err}) in {self.output_dir}; {kept}",
            iteration=iteration,
            checkpoint_iteration=kept_at,
        )

    def save_checkpoint(self) -> None:
        """Write the checkpoint of where the run stands, then metrics.json."""
        self.logger.flush()  # TensorBoard holds every step the checkpoint covers
        state = self.state
        persistence.save_run(
            self.checkpoint_path,
            state=state,
            policy=self.policy,
            config=self.config,
            elapsed_s=state.elapsed_s + time.perf_counter() - self._session_start,
            task=self.task,
            algorithm=self.algorithm,
        )
        state.checkpoint_iteration = state.iteration
        self.summary.update(iteration=state.iteration, checkpoint_iteration=state.iteration)
        self.write_summary()

    def write_summary(self) -> None:
        """metrics.json: the summary so far, the latest evaluation, the history."""
        persistence.write_summary(self.output_dir, self.summary, self.state.history)
