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

A data-parallel run (``group`` of P processes, `pireps_torch.distributed`) runs this loop
in every process: each draws its shards of the N samples in step 1, the update reduces
over all of them, and process 0 alone writes files.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.checkpoint import CHECKPOINT_NAME, checkpoint_file, is_disk_full
from pireps_torch.compatibility import check_compatible
from pireps_torch.distributed import (
    LOCAL,
    PeerFailed,
    SampleGroup,
    accepts_group,
    check_shards,
    run_together,
    shard_sizes,
    sharded_rollout,
)
from pireps_torch.launch import launch_environment
from pireps_torch.logger import RunLogger
from pireps_torch.policies.base import Policy, check_fit_accepts_group
from pireps_torch.tasks.base import Task
from pireps_torch.threads import helper_threads
from pireps_torch.training import persistence
from pireps_torch.training.averaging import PolicyAverage, check_average_from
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
    explain_inference_tensor,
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
        group: the processes of a data-parallel run (`pireps_torch.distributed`; LOCAL:
            this process alone). Every process builds the same parts and settings and runs
            the trainer; each rolls out its shards of the samples, the update and the
            evaluation reduce over all of them, and process 0 alone writes (checkpoint,
            metrics.json, TensorBoard). A fault in any process stops every one (the others
            raise `TrainingFailed` naming it). Resuming needs ``resume_from`` readable by
            every process.
        shards: S, the number of shards the samples of an iteration (and of an evaluation)
            are drawn in, each from its own generator: None is P (the group's size) for a
            fresh run and the checkpoint's for a resumed one; a multiple of P. The samples
            depend on S alone, so a run of one process with ``shards=2`` draws those of a
            run of two processes, and a checkpoint continues on any P that divides its S.
            S = 1 is the plain run's single stream.
        average_from: from this iteration on, also keep the running mean of the policy
            after each update (`PolicyAverage`): it is what is evaluated, drawn and stored
            as the run's result (``result_policy``); the rollouts still come from the
            current iterate. None: off.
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
        group: SampleGroup = LOCAL,
        shards: int | None = None,
        average_from: int | None = None,
    ) -> None:
        check_positive_int("iterations", iterations)
        check_average_from(average_from, iterations)
        check_positive_int("eval_every", eval_every)
        check_int_at_least("eval_samples", eval_samples, 1)
        check_positive_int("checkpoint_every", checkpoint_every)
        check_int_at_least("seed", seed, 0)
        check_compatible(task=task, policy=policy, algorithm=algorithm)
        self.group, self.shards = _check_group(group, shards, policy=policy, algorithm=algorithm)
        self.task, self.policy, self.algorithm = task, policy, algorithm
        self.output_dir = Path(output_dir)
        self.iterations, self.checkpoint_every, self.seed = iterations, checkpoint_every, seed
        self.eval_samples = eval_samples
        self.average = None if average_from is None else PolicyAverage(policy, start=average_from)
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
    def result_policy(self) -> Policy:
        """What the run has learned so far: the running mean of the iterates from
        ``average_from`` on once it holds one (`PolicyAverage`), else the current policy.
        Evaluations, the picture and `load_policy` use it; the rollouts use ``policy``."""
        return self.policy if self.average is None else self.average.current(self.policy)

    @property
    def checkpoint_path(self) -> Path:
        return self.output_dir / CHECKPOINT_NAME

    @property
    def is_writer(self) -> bool:
        """Whether this process writes the run's files (process 0 of the group)."""
        return self.group.rank == 0

    def _start(self) -> RunState:
        """The run's start: afresh, or restored from ``resume_from``."""
        device = self.task.noise_cov.device
        busy = directory_busy(self.output_dir) if self.is_writer else None
        if busy:
            raise ConfigError(busy)
        check_memory(
            task=self.task,
            policy=self.policy,
            algorithm=self.algorithm,
            eval_samples=self.eval_samples,
            device=device,
            processes=self.group.size,
            processes_here=_processes_here(self.group.size),
        )
        if self.resume_from is None:
            state = persistence.fresh_state(
                output_dir=self.output_dir,
                algorithm=self.algorithm,
                seed=self.seed,
                device=device,
                config=self.config,
                shards=self.group.size if self.shards is None else self.shards,
                group=self.group,
            )
        else:
            state = persistence.restored_state(
                self.resume_from,
                output_dir=self.output_dir,
                policy=self.policy,
                algorithm=self.algorithm,
                device=device,
                config=self.config,
                iterations=self.iterations,
                shards=self.shards,
                group=self.group,
                average=self.average,
            )
        self._check_shard_sizes(state.shards, state.iteration)
        return state

    def _check_shard_sizes(self, shards: int, done: int) -> None:
        """Every batch still to come has at least one sample per shard."""
        if shards == 1:
            return
        batches = {"eval_samples": self.eval_samples}
        for iteration in range(done + 1, self.iterations + 1):
            batches.setdefault(
                f"the rollouts of iteration {iteration}", self._rollouts_at(iteration)
            )
        for name, count in batches.items():
            try:
                shard_sizes(count, shards)
            except ValueError as err:
                raise ConfigError(f"{name}: {err}") from err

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
        run_together(self.group, self._start, what="the checks of the start")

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
        self.state = state = run_together(self.group, self._start, what="the checks of the start")
        resumed = self.resume_from is not None
        in_place = resumed and self.resume_from.parent.resolve() == self.output_dir.resolve()
        writer = self.is_writer

        def open_files() -> RunLogger | NullLogger:
            if not writer:
                return NullLogger(log_dir=self.output_dir)
            hold_directory(self.output_dir)  # until the run ends; the OS drops it if killed
            try:
                return RunLogger(
                    log_dir=self.output_dir, purge_step=state.iteration + 1 if in_place else None
                )
            except BaseException:
                release_directory(self.output_dir)
                raise

        self.logger = run_together(self.group, open_files, what="opening the run's files")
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
            # What the run computed with: results are bit-for-bit reproducible at a given
            # count only (reductions split over threads add in another order). Helper
            # threads change no result (`pireps_torch.threads.split_batch`).
            "math_threads": torch.get_num_threads(),
            "helper_threads": helper_threads(),
        }
        try:
            self._hook(callbacks, "on_training_start")
            if state.iteration == 0:
                self._untrained_row(callbacks)
            for iteration in range(state.iteration + 1, self.iterations + 1):
                self._iteration(iteration, callbacks)
            self._hook(callbacks, "on_training_end")
            summary["status"] = "completed"
        except PeerFailed as err:  # another process failed; its own error is in its log
            failed = self.peer_failure(err)
            summary.update(status="failed", failed_iteration=failed.iteration, error=str(failed))
            raise failed from err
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
                if writer:
                    release_directory(self.output_dir)
        return summary

    def _hook(self, callbacks: list[Callback], name: str, *args: Any) -> None:
        """Call hook ``name`` of every callback; in a data-parallel run each call is made
        by every process together (`run_together`), so one that raises anywhere stops all."""
        for cb in callbacks:
            hook = getattr(cb, name)
            run_together(
                self.group,
                lambda hook=hook: hook(self, *args),
                what=f"{type(cb).__name__}.{name}",
            )

    def _untrained_row(self, callbacks: list[Callback]) -> None:
        """Row 0 of a fresh run: what the callbacks add (the untrained policy's evaluation)."""
        metrics: dict[str, float] = {}
        self._hook(callbacks, "on_update_end", 0, metrics)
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
        if not self.is_writer:  # the summary is returned; process 0 writes it
            self.logger.close()
            return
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
        state, group = self.state, self.group
        num_samples = self._rollouts_at(iteration)
        stage = "rollout"

        def draw():
            batch = sharded_rollout(
                self.task, self.policy, num_samples, generators=state.train_gens, group=group
            )
            check_finite_batch(batch)
            return batch

        try:
            t0 = time.perf_counter()
            traj = run_together(group, draw, what="the rollout")
            t1 = time.perf_counter()
            stage = "update"
            shared = {} if group.size == 1 else {"group": group}
            algorithm_state, update_metrics = self.algorithm.update(
                self.task, self.policy, traj, state.algorithm_state, **shared
            )
            check_finite_policy(self.policy)
        except FAULTS as err:
            raise self.failure(iteration, stage, err) from err
        except RuntimeError as err:
            explained = explain_inference_tensor(err)
            if explained is None:
                raise
            raise explained from err
        state.iteration, state.algorithm_state = iteration, algorithm_state
        if self.average is not None:
            self.average.update(self.policy, iteration)
        if group.size == 1:
            train_return = float(traj.returns().mean())
            train_objective = float(traj.pi_objective(self.task.temperature).mean())
        else:  # the means over all N: one reduction of both sums
            sums = group.sum(
                torch.stack([traj.returns().sum(), traj.pi_objective(self.task.temperature).sum()])
            )
            train_return, train_objective = (float(v) / num_samples for v in sums)
        metrics = {
            "train/return": train_return,
            "train/pi_objective": train_objective,
            # rollouts of the task (the real system) so far: the sum of rollouts_at, a pure
            # function of the iteration, so resume stays exact
            "train/samples": float(sum(self._rollouts_at(i) for i in range(1, iteration + 1))),
            **update_metrics,
            "time/rollout": t1 - t0,
        }
        if self.average is not None:
            metrics["train/averaged_iterates"] = float(self.average.count)
        self._hook(callbacks, "on_update_end", iteration, metrics)
        metrics["time/iteration"] = time.perf_counter() - t0
        self._log(iteration, metrics)
        self.summary["iteration"] = iteration
        self._hook(callbacks, "on_iteration_end", iteration, metrics)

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

    def peer_failure(self, err: PeerFailed) -> TrainingFailed:
        """The `TrainingFailed` of a process whose peer failed (`run_together`)."""
        iteration = self.state.iteration
        kept_at = self.state.checkpoint_iteration
        kept = (
            "no checkpoint had been written yet"
            if kept_at is None
            else f"process 0 keeps the last good checkpoint, of iteration {kept_at}"
        )
        return TrainingFailed(
            f"iteration {iteration}: {str(err).rstrip('.')}; {kept}",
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
        """Write the checkpoint of where the run stands, then metrics.json.

        Every process of a data-parallel run calls it (the shard generators' states are
        gathered); process 0 writes, and a failed write fails every process.
        """
        state = self.state

        def write() -> None:
            self.logger.flush()  # TensorBoard holds every step the checkpoint covers
            persistence.save_run(
                self.checkpoint_path,
                state=state,
                policy=self.policy,
                config=self.config,
                elapsed_s=state.elapsed_s + time.perf_counter() - self._session_start,
                task=self.task,
                algorithm=self.algorithm,
                group=self.group,
                average=self.average,
            )
            if self.is_writer:
                self.write_summary()

        run_together(self.group, write, what="writing the checkpoint")
        state.checkpoint_iteration = state.iteration
        self.summary.update(iteration=state.iteration, checkpoint_iteration=state.iteration)

    def write_summary(self) -> None:
        """metrics.json: the summary so far, the latest evaluation, the history (process 0
        of a data-parallel run; the others write nothing)."""
        if self.is_writer:
            persistence.write_summary(self.output_dir, self.summary, self.state.history)


class NullLogger:
    """The logger of a process that writes nothing (rank ≠ 0 of a data-parallel run)."""

    def __init__(self, *, log_dir: str | os.PathLike) -> None:
        self.log_dir = Path(log_dir)
        self.tensorboard_dir = self.log_dir / "tb"

    def log(self, step: int, metrics: dict[str, float]) -> None:
        pass

    def replay(self, history: list[dict[str, float]]) -> None:
        pass

    def log_hparams(self, hparams: Any, metric_tags: list[str]) -> None:
        pass

    def log_image(self, tag: str, image: Any, step: int) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def _check_group(
    group: object, shards: object, *, policy: object, algorithm: object
) -> tuple[SampleGroup, int | None]:
    """The group and shard count of a `Trainer`, and what a run of several processes needs
    of the parts.

    Raises:
        TypeError: ``group`` is no `SampleGroup`.
        ConfigError: ``shards`` not a multiple of the group's size; in a run of several
            processes, an algorithm whose ``update`` (or a policy whose ``fit``) takes no
            ``group`` keyword.
    """
    if not isinstance(group, SampleGroup):
        raise TypeError(
            f"group must be a SampleGroup (pireps_torch.distributed.LOCAL or ProcessGroup()), "
            f"got {type(group).__name__}"
        )
    if shards is not None:
        try:
            check_shards(shards, group)
        except ValueError as err:
            raise ConfigError(str(err)) from err
    if group.size > 1:
        if not accepts_group(getattr(algorithm, "update", None)):
            raise ConfigError(
                f"a data-parallel run (several processes) needs an algorithm whose update takes "
                f"the keyword group: SampleGroup; {type(algorithm).__name__}.update does not "
                f"(model-based PI-REPS runs in one process only)"
            )
        if getattr(algorithm, "dual_solver", None) == "lbfgs":
            raise ConfigError(
                "algorithm.dual_solver='lbfgs' solves each dual on one process; a data-parallel "
                "run needs dual_solver='newton', which solves the dual of all samples exactly"
            )
        check_fit_accepts_group(policy)
    return group, shards


def _processes_here(processes: int) -> int | None:
    """How many of the run's ``processes`` share this machine, from the launcher's
    environment when it describes this run (None, i.e. all of them, when it does not)."""
    if processes == 1:
        return 1
    try:
        place = launch_environment()
    except ConfigError:
        return None
    return place.local_world_size if place.world_size == processes else None
