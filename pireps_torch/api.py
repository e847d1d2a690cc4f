"""Training in one call, from plain Python.

Example:
    >>> import pireps_torch as pt
    >>> task = pt.SwingUpTask()                          # the paper's double link
    >>> policy = pt.LinearGaussianPolicy.for_task(task)
    >>> summary = pt.train(task, policy, pt.PIREPS(), iterations=100, output_dir="runs/double_link")
    >>> policy = pt.load_policy("runs/double_link")
    >>> u = policy.act(t, x)
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Any

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.describe import DescriptionError, describe
from pireps_torch.distributed import LOCAL, SampleGroup
from pireps_torch.policies.base import Policy
from pireps_torch.tasks.base import Task
from pireps_torch.threads import AUTO, algorithm_samples, apply_threads
from pireps_torch.training.callbacks import Callback, IterationFunction
from pireps_torch.training.loop import Trainer


def train(
    task: Task,
    policy: Policy,
    algorithm: Algorithm,
    *,
    iterations: int = 100,
    output_dir: str | os.PathLike,
    seed: int = 0,
    eval_every: int = 10,
    eval_samples: int = 1000,
    checkpoint_every: int = 10,
    callbacks: Iterable[Callback | IterationFunction] = (),
    resume_from: str | os.PathLike | None = None,
    threads: int | str = AUTO,
    group: SampleGroup = LOCAL,
    shards: int | None = None,
    average_from: int | None = None,
) -> dict[str, Any]:
    """Train ``policy`` (in place) on ``task`` with ``algorithm``; the run goes to ``output_dir``.

    Writes TensorBoard events (``tb/``), ``metrics.json`` and ``checkpoint.pt``, which
    ``load_policy(output_dir)`` reloads. The arguments are those of `Trainer`.

    Args:
        task: the control problem, e.g. ``SwingUpTask()``.
        policy: the policy to improve, e.g. ``LinearGaussianPolicy.for_task(task)``.
        algorithm: e.g. ``PIREPS()``.
        iterations: policy updates in all (a resumed run counts those already done).
        output_dir: the run's directory; a fresh run refuses one that holds a checkpoint.
        seed: seeds the training stream (evaluation and the picture use their own).
        eval_every: evaluate the mean policy every this many iterations (and at 0 and the end).
        eval_samples: fresh noisy rollouts per evaluation.
        checkpoint_every: write the checkpoint every this many iterations (and at the end).
        callbacks: `pireps_torch.training.Callback` objects, or functions
            ``f(iteration, metrics)`` called after each iteration.
        resume_from: a run directory (or checkpoint) to continue; ``output_dir`` itself
            continues the run in place.
        threads: torch's math threads for the run: ``'auto'`` (`pireps_torch.threads`: the
            CPUs this process may use, and only as many as pay at the batch's size) or an
            integer.
        group: the processes of a data-parallel run, e.g.
            ``pireps_torch.distributed.ProcessGroup()`` after
            ``torch.distributed.init_process_group``; every process calls `train` with the
            same arguments and process 0 alone writes (docs/parallel.md).
        shards: the number of shards the samples are drawn in (None: the group's size for a
            fresh run, the checkpoint's on resume); see `Trainer`.
        average_from: from this iteration on, also keep the running mean of the policy
            after each update, evaluate it and return it from `load_policy` (None: off;
            `pireps_torch.training.averaging`). ``policy`` itself ends as the last
            iterate; the run's result is ``load_policy(output_dir)``.

    Returns:
        The run's summary, as in metrics.json: ``status``, ``final`` (the last evaluation's
        ``eval/…`` figures), ``wall_time_s``, ``math_threads`` (torch's intra-op threads,
        on which bitwise reproducibility depends), ``helper_threads`` (those of the dual's
        Gram products, which change no result), ``output_dir``, ``history`` excluded.

    Raises:
        TrainingFailed: a numerical fault stopped the run; the last good checkpoint is kept.
        ConfigError: the parts do not fit together, or the resume point does not fit.
    """
    if not isinstance(output_dir, (str, os.PathLike)):
        raise TypeError(
            f"output_dir must be a directory path (str or os.PathLike), got {output_dir!r}"
        )
    settings = {
        "seed": seed,
        "iterations": iterations,
        "eval_every": eval_every,
        "eval_samples": eval_samples,
        "checkpoint_every": checkpoint_every,
        **({} if average_from is None else {"average_from": average_from}),
        **_descriptions(task=task, policy=policy, algorithm=algorithm),
    }
    apply_threads(threads, num_samples=algorithm_samples(algorithm))
    trainer = Trainer(
        task=task,
        policy=policy,
        algorithm=algorithm,
        output_dir=output_dir,
        iterations=iterations,
        eval_every=eval_every,
        eval_samples=eval_samples,
        checkpoint_every=checkpoint_every,
        seed=seed,
        callbacks=callbacks,
        config=settings,
        resume_from=resume_from,
        group=group,
        shards=shards,
        average_from=average_from,
    )
    return trainer.run()


def _descriptions(**parts: Any) -> dict[str, Any]:
    """The parts' constructor arguments as the run's settings, so that resuming with other
    parts is refused as on the command line; a part that cannot describe itself (a user's
    class with non-plain arguments) is left out of the check."""
    described = {}
    for name, part in parts.items():
        try:
            described[name] = describe(part)
        except DescriptionError:
            continue
    return described
