"""What happens around the loop, as callbacks: evaluation, checkpoints, hparams, pictures, progress.

A callback overrides any of four hooks; the `Trainer` calls them in this order:

- ``on_training_start(trainer)``: the run's start is known (``trainer.state``, fresh or
  restored) and its logger is open; nothing of this process is logged yet.
- ``on_update_end(trainer, iteration, metrics)``: after the iteration's update (for a fresh
  run also at iteration 0, before any rollout: the untrained policy), before its row is
  logged; a callback may add figures to ``metrics``.
- ``on_iteration_end(trainer, iteration, metrics)``: after the row of iteration ≥ 1 is logged.
- ``on_training_end(trainer)``: after the last iteration, when training completed.

The trainer runs its own callbacks first (`default_callbacks`), then the caller's. In a
data-parallel run every process calls every hook (each call together, so that one raising
anywhere stops all); a callback that writes files should do so only where
``trainer.is_writer`` (process 0). A plain
function ``f(iteration, metrics)`` may stand for a callback: it is called at the end of each
iteration. Raising from a hook stops the run (a `TrainingFailed` for a numerical fault, via
``trainer.failure``; KeyboardInterrupt records the run as interrupted).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from pireps_torch.evaluation import evaluate
from pireps_torch.logger import flatten_config
from pireps_torch.startup import collection_deferred
from pireps_torch.training.faults import FAULTS
from pireps_torch.training.persistence import RESUMABLE_KEYS

if TYPE_CHECKING:
    from pireps_torch.training.loop import Trainer

# The picture of the final policy draws from its own stream.
RENDER_SEED_OFFSET = 2_000_003

IterationFunction = Callable[[int, dict[str, float]], None]


class Callback:
    """Base class: every hook does nothing; override the ones you need."""

    def on_training_start(self, trainer: Trainer) -> None:
        """The run's start is known and its logger is open."""

    def on_update_end(self, trainer: Trainer, iteration: int, metrics: dict[str, float]) -> None:
        """The iteration's update is done (iteration 0: the untrained policy); add to ``metrics``."""

    def on_iteration_end(self, trainer: Trainer, iteration: int, metrics: dict[str, float]) -> None:
        """The row of ``iteration`` (≥ 1) is logged."""

    def on_training_end(self, trainer: Trainer) -> None:
        """The last iteration is done and training completed."""


class FunctionCallback(Callback):
    """A plain function ``function(iteration, metrics)`` called at the end of each iteration."""

    def __init__(self, function: IterationFunction) -> None:
        self.function = function

    def on_iteration_end(self, trainer: Trainer, iteration: int, metrics: dict[str, float]) -> None:
        self.function(iteration, metrics)


def as_callback(callback: Callback | IterationFunction) -> Callback:
    """``callback`` itself, or a plain function wrapped in `FunctionCallback`."""
    if isinstance(callback, Callback):
        return callback
    if callable(callback):
        return FunctionCallback(callback)
    raise TypeError(
        f"a callback is a Callback or a function (iteration, metrics), got {callback!r}"
    )


class EvaluationCallback(Callback):
    """Every ``every`` iterations, at 0 and at the last: the mean policy on fresh noisy
    rollouts (docs/algorithm.md §5), added to the row as ``eval/…`` with ``time/eval``.
    The policy evaluated is ``trainer.result_policy`` (the running mean of the iterates
    once a run with ``average_from`` has started it).

    Draws from the run's evaluation streams (``trainer.state.eval_gens``, one per shard),
    which the checkpoint holds, so a resumed run evaluates on the same rollouts as the
    uninterrupted one. In a data-parallel run every process draws its shards and every
    process gets the figures of all of them (`pireps_torch.evaluation.evaluate`).

    Args:
        every: evaluate every this many iterations.
        num_samples: rollouts per evaluation.
    """

    def __init__(self, *, every: int, num_samples: int) -> None:
        self.every, self.num_samples = every, num_samples

    def on_update_end(self, trainer: Trainer, iteration: int, metrics: dict[str, float]) -> None:
        if iteration % self.every != 0 and iteration != trainer.iterations:
            return
        start = time.perf_counter()
        try:
            figures = evaluate(
                trainer.task,
                trainer.result_policy,
                self.num_samples,
                generator=trainer.state.eval_gens,
                group=trainer.group,
            )
            bad = {k: v for k, v in figures.items() if not math.isfinite(v)}
            if bad:
                raise FloatingPointError(f"the evaluation's figures are not finite: {bad}")
        except FAULTS as err:
            raise trainer.failure(iteration, "evaluation", err) from err
        metrics.update({f"eval/{k}": v for k, v in figures.items()})
        metrics["time/eval"] = time.perf_counter() - start


class CheckpointCallback(Callback):
    """Writes the checkpoint (and metrics.json) every ``every`` iterations and at the end.

    An iteration that fails writes none, so the checkpoint on disk is the last good one.
    """

    def __init__(self, *, every: int) -> None:
        self.every = every

    def on_iteration_end(self, trainer: Trainer, iteration: int, metrics: dict[str, float]) -> None:
        if iteration % self.every == 0 or iteration == trainer.iterations:
            trainer.save_checkpoint()

    def on_training_end(self, trainer: Trainer) -> None:
        if trainer.state.checkpoint_iteration != trainer.iterations:  # resumed at the end already
            trainer.save_checkpoint()


class HParamsCallback(Callback):
    """Records the run's settings for TensorBoard's HParams tab once, with the first evaluation.

    The settings are the flattened config without `RESUMABLE_KEYS` (plus ``iterations``); a
    run built without a config records its seed and N. The metric columns are the ``eval/…``
    figures of iteration 0 and the training return and objective.
    """

    def on_update_end(self, trainer: Trainer, iteration: int, metrics: dict[str, float]) -> None:
        if iteration != 0:
            return
        config = trainer.config
        hparams = (
            flatten_config(config)
            if config
            else {
                "seed": trainer.seed,
                "num_samples": trainer.algorithm.num_samples,
            }
        )
        hparams = {k: v for k, v in hparams.items() if k.split(".")[0] not in RESUMABLE_KEYS}
        hparams["iterations"] = trainer.iterations
        tags = [k for k in metrics if k.startswith("eval/")]
        trainer.logger.log_hparams(hparams, [*tags, "train/return", "train/pi_objective"])


class SwingUpPictureCallback(Callback):
    """At the end, the swing-up of the final policy as in Fig. 2 and 6, as image ``eval/swing_up``.

    Only for tasks it can draw (`pireps_torch.render.can_render`), by the process that
    writes (process 0 of a data-parallel run). The only part of training that needs
    matplotlib, imported here, when the picture is drawn.
    """

    def on_training_end(self, trainer: Trainer) -> None:
        if not trainer.is_writer:
            return
        with collection_deferred():  # matplotlib (`pireps_torch.startup`)
            from pireps_torch.render import can_render, swing_up_image

        if not can_render(trainer.task):
            return
        device = trainer.task.noise_cov.device
        generator = torch.Generator(device=device).manual_seed(trainer.seed + RENDER_SEED_OFFSET)
        image = swing_up_image(trainer.task, trainer.result_policy, generator=generator)
        trainer.logger.log_image("eval/swing_up", image, trainer.iterations)


class ProgressCallback(Callback):
    """A tqdm progress bar showing the latest evaluation and training return (the CLI's).

    Call `close` when the run ends, however it ends.

    Args:
        total: iterations in all.
        enabled: False shows nothing.
        desc: the bar's label.
    """

    SHOWN = ("eval/balance_error", "eval/success_rate", "eval/return")

    def __init__(self, *, total: int, enabled: bool = True, desc: str = "PI-REPS") -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, disable=not enabled, dynamic_ncols=True)
        self.shown: dict[str, float] = {}

    def on_iteration_end(self, trainer: Trainer, iteration: int, metrics: dict[str, float]) -> None:
        for key in self.SHOWN:
            if key in metrics:
                self.shown[key.split("/")[1]] = metrics[key]
        self.shown["return"] = metrics["train/return"]
        self.bar.set_postfix({k: f"{v:.4g}" for k, v in self.shown.items()}, refresh=False)
        self.bar.update(iteration - self.bar.n)

    def close(self) -> None:
        self.bar.close()


def default_callbacks(
    *, eval_every: int, eval_samples: int, checkpoint_every: int
) -> list[Callback]:
    """What every `Trainer` runs, in order: evaluation (it fills the row the others read),
    the hparams record, checkpoints, the final picture."""
    return [
        EvaluationCallback(every=eval_every, num_samples=eval_samples),
        HParamsCallback(),
        CheckpointCallback(every=checkpoint_every),
        SwingUpPictureCallback(),
    ]


__all__ = [
    "Callback",
    "CheckpointCallback",
    "EvaluationCallback",
    "FunctionCallback",
    "HParamsCallback",
    "ProgressCallback",
    "SwingUpPictureCallback",
    "as_callback",
    "default_callbacks",
]
