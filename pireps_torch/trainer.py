"""The training loop: sample, update, evaluate, log, checkpoint. No Hydra in here."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.checkpoint import save_checkpoint
from pireps_torch.evaluation import evaluate
from pireps_torch.logger import RunLogger
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import RolloutDiverged, rollout
from pireps_torch.tasks.base import Task
from pireps_torch.validation import check_int_at_least, check_positive_int

log = logging.getLogger(__name__)

# Evaluation draws from its own stream, far from any training seed's.
EVAL_SEED_OFFSET = 1_000_003

IterationCallback = Callable[[int, dict[str, float]], None]


class TrainingFailed(RuntimeError):
    """Training stopped on a numerical fault; the last good checkpoint is kept."""


class Trainer:
    """Runs an algorithm on a task for a number of iterations and records everything.

    Each iteration: N rollouts of the current policy, the algorithm's update, and every
    ``eval_every`` iterations an evaluation of the mean policy on fresh noisy rollouts
    (ALGORITHM.md §5). Writes to ``output_dir``: TensorBoard events (``tb/``),
    ``metrics.json`` and ``checkpoint.pt``.

    Args:
        task: the control problem.
        policy: the policy to improve (updated in place).
        algorithm: e.g. `PIREPS`; needs ``num_samples``, ``init_state()`` and ``update(...)``.
        output_dir: where the run's files go.
        iterations: number of updates.
        eval_every: evaluate every this many iterations (and at 0 and at the end).
        eval_samples: rollouts per evaluation.
        checkpoint_every: write the checkpoint every this many iterations (and at the end).
        seed: seeds the training stream; evaluation uses seed + 1_000_003.
        policy_kwargs: how to rebuild the policy from the checkpoint (plain values).
        config: the resolved configuration, stored in metrics.json and the checkpoint.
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
    ) -> None:
        check_positive_int("iterations", iterations)
        check_positive_int("eval_every", eval_every)
        check_int_at_least("eval_samples", eval_samples, 1)
        check_positive_int("checkpoint_every", checkpoint_every)
        check_int_at_least("seed", seed, 0)
        self.task, self.policy, self.algorithm = task, policy, algorithm
        self.output_dir = Path(output_dir)
        self.iterations, self.eval_every, self.eval_samples = iterations, eval_every, eval_samples
        self.checkpoint_every, self.seed = checkpoint_every, seed
        self.policy_kwargs = dict(policy_kwargs or {})
        self.config = dict(config or {})

    def _generator(self, seed: int) -> torch.Generator:
        device = self.task.noise_cov.device
        return torch.Generator(device=device).manual_seed(seed)

    def _evaluate(self, generator: torch.Generator) -> dict[str, float]:
        start = time.perf_counter()
        figures = evaluate(self.task, self.policy, self.eval_samples, generator=generator)
        metrics = {f"eval/{k}": v for k, v in figures.items()}
        metrics["time/eval"] = time.perf_counter() - start
        return metrics

    def _checkpoint(self, iteration: int, train_gen: torch.Generator, eval_gen: torch.Generator) -> None:
        save_checkpoint(
            self.output_dir / "checkpoint.pt", policy=self.policy, policy_kwargs=self.policy_kwargs,
            iteration=iteration,
            extra={"config": self.config, "rng": {"train": train_gen.get_state(), "eval": eval_gen.get_state()}},
        )

    def run(self, callback: IterationCallback | None = None) -> dict[str, Any]:
        """Train; returns the summary (final evaluation, wall time, file locations).

        Args:
            callback: called as ``callback(iteration, metrics)`` after every iteration
                (the command line uses it for the progress bar).

        Raises:
            TrainingFailed: a rollout diverged; metrics.json says at which iteration.
        """
        self.output_dir.mkdir(parents=True, exist_ok=True)
        logger = RunLogger(log_dir=self.output_dir)
        train_gen, eval_gen = self._generator(self.seed), self._generator(self.seed + EVAL_SEED_OFFSET)
        state = self.algorithm.init_state()
        num_samples = self.algorithm.num_samples
        start = time.perf_counter()
        summary: dict[str, Any] = {"config": self.config, "status": "running"}
        final_eval: dict[str, float] = {}
        try:
            final_eval = self._evaluate(eval_gen)
            logger.log(0, {**final_eval, "train/samples": 0.0})
            for iteration in range(1, self.iterations + 1):
                t0 = time.perf_counter()
                try:
                    traj = rollout(self.task, self.policy, num_samples, generator=train_gen)
                except RolloutDiverged as err:
                    raise TrainingFailed(
                        f"iteration {iteration}: {err}; the checkpoint of the last good iteration is kept"
                    ) from err
                t1 = time.perf_counter()
                state, update_metrics = self.algorithm.update(self.task, self.policy, traj, state)
                metrics = {
                    "train/return": float(traj.returns().mean()),
                    "train/pi_objective": float(traj.pi_objective(self.task.temperature).mean()),
                    "train/samples": float(iteration * num_samples),
                    **update_metrics,
                    "time/rollout": t1 - t0,
                }
                if iteration % self.eval_every == 0 or iteration == self.iterations:
                    final_eval = self._evaluate(eval_gen)
                    metrics.update(final_eval)
                metrics["time/iteration"] = time.perf_counter() - t0
                logger.log(iteration, metrics)
                if iteration % self.checkpoint_every == 0 or iteration == self.iterations:
                    self._checkpoint(iteration, train_gen, eval_gen)
                if callback is not None:
                    callback(iteration, metrics)
            summary["status"] = "completed"
        except BaseException as err:
            summary.update(status="failed", error=f"{type(err).__name__}: {err}")
            raise
        finally:
            summary.update(
                wall_time_s=time.perf_counter() - start,
                final={k: v for k, v in final_eval.items() if k.startswith("eval/")},
                output_dir=str(self.output_dir), tensorboard_dir=str(logger.tensorboard_dir),
            )
            logger.write_json("metrics.json", summary)
            logger.close()
        return summary
