"""Model-based PI-REPS (docs/algorithm.md §4; paper §4.1, Fig. 4b).

The real trajectories only train a model; the policy learns from virtual ones. Each
iteration the trainer hands over the newest real batch (``rollouts_at``: ``initial_rollouts``
at iteration 1, ``rollouts_per_iteration`` after), and `PIREPSModelBased.update`

1. measures the last fit's one-step prediction error on that batch (held out: it has not
   joined the training data yet; ``model/…`` metrics),
2. adds it to the buffer of all real transitions and has its `ModelLearner`
   (`pireps_torch.algorithms.models`: the paper's per-step linear-Gaussian models, an MLP
   ensemble, or one of your own) fit the model of the whole buffer,
3. ``updates_per_fit`` times: samples ``pireps.num_samples`` virtual trajectories from the
   model with the current policy and does one update of its ``pireps`` (a full `PIREPS`,
   every option of which applies) on them.

Everything the next update needs, the real buffer and the last fit included, lives in
`ModelBasedState`, so a checkpoint resumes the run exactly. Virtual randomness comes from
``seed`` and the update count only, the model's training randomness from ``seed`` and the
number of fits.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from pireps_torch.algorithms.models import LearnedModel, LinearModelLearner, ModelLearner
from pireps_torch.algorithms.pireps import PIREPS, PIREPSState
from pireps_torch.dynamics.base import Dynamics, clip_torque
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import Trajectories, rollout
from pireps_torch.tasks.base import Task
from pireps_torch.validation import (
    ConfigError,
    check_int_at_least,
    check_non_negative,
    check_positive,
)

# The model's metrics (TensorBoard group "model").
MODEL_TAG = "model/"
# Virtual rollouts draw from seed · this + update count: far from any other stream.
VIRTUAL_SEED_STRIDE = 1_000_033
# The model's k-th fit draws from seed · VIRTUAL_SEED_STRIDE + this + k.
FIT_SEED_OFFSET = 2**40


@dataclass(frozen=True)
class ModelBasedState:
    """What model-based PI-REPS carries between iterations (all plain, checkpointable).

    Attributes:
        states: x_0 … x_T of every real trajectory so far, (T+1, M, n); empty before the first.
        controls: their total controls ũ_t, (T, M, m).
        batch: the iteration that collected each trajectory, (M,) int64.
        updates: PI-REPS updates done so far (the virtual stream's counter).
        model: the last fit as plain tensors (its ``state_dict()``, e.g. of `LinearModels` or
            `MLPEnsemble`); empty before the first. The next update measures its held-out
            error with it, and the next fit may start from it (the ensemble's does).
        pireps: the inner PI-REPS state.
    """

    states: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    controls: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    batch: torch.Tensor = field(default_factory=lambda: torch.empty(0, dtype=torch.int64))
    updates: int = 0
    model: dict[str, torch.Tensor] = field(default_factory=dict)
    pireps: PIREPSState = field(default_factory=PIREPSState)

    @property
    def num_real(self) -> int:
        return 0 if self.states.dim() < 3 else self.states.shape[1]


class VirtualTask:
    """The real task with its dynamics replaced by a model: same x_0, rewards, control
    noise, λ and command clipping (a `Task`; every member but ``dynamics`` is the real task's).

    Args:
        task: the real task.
        dynamics: the model's virtual system (`ModelLearner.dynamics`).
    """

    def __init__(self, task: Task, dynamics: Dynamics) -> None:
        self.task, self.dynamics = task, dynamics
        self.horizon, self.temperature = task.horizon, task.temperature
        self.noise_cov = task.noise_cov
        self.clip_command, self.torque_limit = task.clip_command, task.torque_limit

    @property
    def state_dim(self) -> int:
        return self.task.state_dim

    @property
    def action_dim(self) -> int:
        return self.task.action_dim

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The real task's x_0 ~ μ, shape (N, n)."""
        return self.task.initial_state(num_samples, generator)

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """The real task's r_t(x_t), (T+1, N, n) → (T+1, N)."""
        return self.task.reward(states)

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """The real task's evaluation figures, of virtual trajectories."""
        return self.task.metrics(trajectories)

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """The real task's saturation of the command, (..., m) → (..., m)."""
        return self.task.saturate(u)


class PIREPSModelBased:
    """PI-REPS on virtual rollouts from a learned model of the system.

    Args:
        pireps: the PI-REPS update done on the virtual rollouts; its ``num_samples`` is the
            number of virtual trajectories per update (default: the paper's 1000, the other
            settings `PIREPS`'s defaults).
        model: the `ModelLearner` (default: `LinearModelLearner()`, the paper's models).
        initial_rollouts: real trajectories before the first update (paper: 25).
        rollouts_per_iteration: real trajectories per later iteration (paper: 5); the
            algorithm's ``num_samples``.
        updates_per_fit: PI-REPS updates per model fit, each on fresh virtual rollouts.
        torque_limit: the symmetric limit at which the real system saturates the total
            control ũ, one number or one per control; the model sees sat(ũ) and its virtual
            system saturates the same way. None: no saturation (the configs take the task's
            ``torque_limit``). Ignored for a task that clips the command before the noise
            (``clip_command``): its rollouts clip, its dynamics does not.
        state_margin: if set, virtual states are clipped to the range of the real states at
            each step, widened by this fraction of it (the model is valid only near its data);
            None: unbounded.
        seed: of the virtual rollouts and the model's training (the configs pass the run's
            ``seed``).
    """

    def __init__(
        self,
        *,
        pireps: PIREPS | None = None,
        model: ModelLearner | None = None,
        initial_rollouts: int = 25,
        rollouts_per_iteration: int = 5,
        updates_per_fit: int = 1,
        torque_limit: float | Sequence[float] | None = None,
        state_margin: float | None = None,
        seed: int = 0,
    ) -> None:
        pireps = PIREPS(num_samples=1000) if pireps is None else pireps
        model = LinearModelLearner() if model is None else model
        if not isinstance(model, ModelLearner):
            raise ConfigError(
                f"model must be a ModelLearner (pireps_torch.algorithms.models), got "
                f"{type(model).__module__}.{type(model).__qualname__}"
            )
        check_int_at_least("initial_rollouts", initial_rollouts, 1)
        check_int_at_least("rollouts_per_iteration", rollouts_per_iteration, 1)
        check_int_at_least("updates_per_fit", updates_per_fit, 1)
        if torque_limit is not None:
            many = isinstance(torque_limit, Sequence) and not isinstance(torque_limit, str)
            for index, limit in enumerate(torque_limit if many else [torque_limit]):
                check_positive(f"torque_limit[{index}]" if many else "torque_limit", limit)
            torque_limit = [float(v) for v in torque_limit] if many else float(torque_limit)
        if state_margin is not None:
            check_non_negative("state_margin", state_margin)
        check_int_at_least("seed", seed, 0)
        self.pireps, self.model = pireps, model
        self.initial_rollouts, self.rollouts_per_iteration = (
            initial_rollouts,
            rollouts_per_iteration,
        )
        self.updates_per_fit, self.torque_limit = updates_per_fit, torque_limit
        self.state_margin = None if state_margin is None else float(state_margin)
        self.seed = seed

    @property
    def num_samples(self) -> int:
        """Real trajectories per iteration after the first (the Algorithm protocol's N)."""
        return self.rollouts_per_iteration

    def constructor_arguments(self) -> dict[str, Any]:
        """The keyword arguments as plain values; ``pireps`` and ``model`` as descriptions
        ``{"class": "module.QualName", "kwargs": {…}}`` of their own arguments."""

        def description(part: Any) -> dict[str, Any]:
            cls = type(part)
            return {
                "class": f"{cls.__module__}.{cls.__qualname__}",
                "kwargs": part.constructor_arguments(),
            }

        return {
            "pireps": description(self.pireps),
            "model": description(self.model),
            "initial_rollouts": self.initial_rollouts,
            "rollouts_per_iteration": self.rollouts_per_iteration,
            "updates_per_fit": self.updates_per_fit,
            "torque_limit": self.torque_limit,
            "state_margin": self.state_margin,
            "seed": self.seed,
        }

    def check_policy(self, policy: Policy) -> None:
        """The nested PIREPS's requirements of the policy (its options' capabilities)."""
        self.pireps.check_policy(policy)

    def rollouts_at(self, iteration: int) -> int:
        """Real trajectories the trainer collects at ``iteration`` (1-based)."""
        return self.initial_rollouts if iteration == 1 else self.rollouts_per_iteration

    def check_task(self, task: Task) -> None:
        """Refuse a task the model cannot be fitted to, before anything runs."""
        if isinstance(self.torque_limit, list) and len(self.torque_limit) != task.action_dim:
            raise ConfigError(
                f"torque_limit has {len(self.torque_limit)} entries but the task has "
                f"action_dim={task.action_dim}; expected one number or {task.action_dim}"
            )
        self.pireps.check_task(task)
        self.model.check_task(task)

    def init_state(self) -> ModelBasedState:
        return ModelBasedState(pireps=self.pireps.init_state())

    # ---- the model ----------------------------------------------------------------------

    def limit(self, task: Task) -> torch.Tensor | None:
        """The saturation of ũ the model applies, (m,) on the task's dtype and device (or None)."""
        if self.torque_limit is None or task.clip_command:
            return None
        like = task.noise_cov
        return torch.as_tensor(self.torque_limit, dtype=like.dtype, device=like.device).expand(
            task.action_dim
        )

    def fit(
        self, task: Task, state: ModelBasedState, previous: LearnedModel | None
    ) -> LearnedModel:
        """The learner's model of the real buffer of ``state``, from ``previous`` (the last fit)."""
        fits = int(state.batch.max())  # 0 at the first fit
        generator = torch.Generator(device=state.states.device).manual_seed(
            self.seed * VIRTUAL_SEED_STRIDE + FIT_SEED_OFFSET + fits
        )
        return self.model.fit(
            state.states,
            clip_torque(state.controls, self.limit(task)),
            batch=state.batch,
            previous=previous,
            generator=generator,
        )

    def state_bounds(self, state: ModelBasedState) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per-step range of the real states, widened by ``state_margin``, each (T+1, n)."""
        if self.state_margin is None:
            return None
        low, high = state.states.amin(dim=1), state.states.amax(dim=1)
        pad = self.state_margin * (high - low)
        return low - pad, high + pad

    def prediction_error(
        self, task: Task, model: LearnedModel, batch: Trajectories
    ) -> dict[str, float]:
        """One-step errors of ``model`` on real transitions it was not fitted on, and the
        learner's own held-out figures (`ModelLearner.held_out_metrics`)."""
        x, x_next = batch.states[:-1], batch.states[1:]
        inputs = clip_torque(batch.controls, self.limit(task))
        error = (model.predict(x, inputs) - x_next).norm(dim=-1)  # (T, N)
        persistence = (x_next - x).norm(dim=-1)  # the error of predicting "no change"
        extra = self.model.held_out_metrics(model, batch.states, inputs)
        return {
            f"{MODEL_TAG}prediction_error": float(error.mean()),
            f"{MODEL_TAG}prediction_error_relative": float(
                error.mean() / persistence.mean().clamp_min(1e-12)
            ),
            **{f"{MODEL_TAG}{k}": v for k, v in extra.items()},
        }

    def _train_metrics(
        self, task: Task, model: LearnedModel, state: ModelBasedState
    ) -> dict[str, float]:
        x, x_next = state.states[:-1], state.states[1:]
        fitted = model.predict(x, clip_torque(state.controls, self.limit(task)))
        return {
            f"{MODEL_TAG}train_error": float((fitted - x_next).norm(dim=-1).mean()),
            f"{MODEL_TAG}noise_std": self.model.noise_std(model),
        }

    # ---- the update ---------------------------------------------------------------------

    def update(
        self, task: Task, policy: Policy, trajectories: Trajectories, state: ModelBasedState
    ) -> tuple[ModelBasedState, dict[str, float]]:
        """Take the new real batch, refit the model, do the PI-REPS update(s) on virtual rollouts."""
        start = time.perf_counter()
        metrics: dict[str, float] = {}
        device = trajectories.states.device
        previous = None
        if state.num_real:
            state = replace(
                state,
                states=state.states.to(device),
                controls=state.controls.to(device),
                batch=state.batch.to(device),
                model={k: v.to(device) for k, v in state.model.items()},
            )
            previous = self.model.load(state.model)
            metrics.update(self.prediction_error(task, previous, trajectories))
        state = append_batch(state, trajectories)
        model = self.fit(task, state, previous)
        state = replace(state, model=model.state_dict())
        metrics.update(self._train_metrics(task, model, state))
        metrics[f"{MODEL_TAG}real_episodes"] = float(state.num_real)
        metrics["time/model"] = time.perf_counter() - start
        pireps_state, updates = state.pireps, state.updates
        bounds, limit = self.state_bounds(state), self.limit(task)
        for _ in range(self.updates_per_fit):
            generator = torch.Generator(device=device).manual_seed(
                self.seed * VIRTUAL_SEED_STRIDE + updates
            )
            dynamics = self.model.dynamics(
                model,
                torque_limit=limit,
                dt=task.dynamics.dt,
                state_bounds=bounds,
                generator=generator,
            )
            virtual = rollout(
                VirtualTask(task, dynamics), policy, self.pireps.num_samples, generator=generator
            )
            pireps_state, update_metrics = self.pireps.update(task, policy, virtual, pireps_state)
            updates += 1
        metrics.update(update_metrics)
        metrics[f"{MODEL_TAG}virtual_return"] = float(virtual.returns().mean())
        return replace(state, pireps=pireps_state, updates=updates), metrics


def append_batch(state: ModelBasedState, trajectories: Trajectories) -> ModelBasedState:
    """The real buffer with ``trajectories`` added as the next batch (on their device)."""
    num, device = trajectories.num_samples, trajectories.states.device
    if not state.num_real:
        batch = torch.zeros(num, dtype=torch.int64, device=device)
        return replace(
            state, states=trajectories.states, controls=trajectories.controls, batch=batch
        )
    batch = torch.full((num,), int(state.batch.max()) + 1, dtype=torch.int64, device=device)
    return replace(
        state,
        states=torch.cat([state.states, trajectories.states], dim=1),  # (T+1, M + N, n)
        controls=torch.cat([state.controls, trajectories.controls], dim=1),
        batch=torch.cat([state.batch, batch]),
    )
