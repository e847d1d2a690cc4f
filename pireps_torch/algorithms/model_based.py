"""Model-based PI-REPS (ALGORITHM.md §4; paper §4.1, Fig. 4b).

The real trajectories only train the models; the policy learns from virtual ones. Each
iteration the trainer hands over the newest real batch (``rollouts_at``: ``initial_episodes``
at iteration 1, ``num_samples`` after), and `PIREPSModelBased.update`

1. measures the current models' one-step prediction error on that batch (held out: it has not
   joined the training data yet; ``train/model_…`` metrics),
2. adds it to the buffer of all real transitions and refits one linear-Gaussian model per
   time step (`pireps_torch.dynamics.learned.fit_linear_models`), old batches down-weighted
   by ``forgetting`` per iteration, neighbouring steps borrowed with ``time_bandwidth``,
3. ``virtual_updates`` times: samples ``virtual_samples`` trajectories from the models with
   the current policy and does one PI-REPS update on them (a composed `PIREPS`).

Everything the next update needs, the real buffer included, lives in `ModelBasedState`, so a
checkpoint resumes the run exactly. Virtual randomness comes from ``seed`` and the update
count only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from pireps_torch.algorithms.pireps import PIREPS, PIREPSState
from pireps_torch.dynamics.learned import LearnedLinearDynamics, LinearModels, fit_linear_models
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import Trajectories, rollout
from pireps_torch.tasks.base import Task
from pireps_torch.validation import (
    ConfigError,
    check_bool,
    check_int_at_least,
    check_non_negative,
    check_positive,
)

# The model's metrics (TensorBoard group "model").
MODEL_TAG = "model/"
# Virtual rollouts draw from seed · this + update count: far from any other stream.
VIRTUAL_SEED_STRIDE = 1_000_033


@dataclass(frozen=True)
class ModelBasedState:
    """What model-based PI-REPS carries between iterations (all plain, checkpointable).

    Attributes:
        states: x_0 … x_T of every real trajectory so far, (T+1, M, n); empty before the first.
        controls: their total controls ũ_t, (T, M, m).
        batch: the iteration that collected each trajectory, (M,) int64.
        updates: PI-REPS updates done so far (the virtual stream's counter).
        pireps: the inner PI-REPS state.
    """

    states: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    controls: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    batch: torch.Tensor = field(default_factory=lambda: torch.empty(0, dtype=torch.int64))
    updates: int = 0
    pireps: PIREPSState = field(default_factory=PIREPSState)

    @property
    def num_real(self) -> int:
        return 0 if self.states.dim() < 3 else self.states.shape[1]


class VirtualTask:
    """The real task with its dynamics replaced by a model: same x_0, rewards, noise and λ."""

    def __init__(self, task: Task, dynamics: Any) -> None:
        self._task, self.dynamics = task, dynamics

    def __getattr__(self, name: str) -> Any:
        return getattr(self._task, name)


class PIREPSModelBased:
    """PI-REPS on virtual rollouts from learned time-varying linear-Gaussian models.

    Args:
        initial_episodes: real trajectories before the first update (paper: 25).
        num_samples: real trajectories per later iteration (paper: 5); the trainer's N.
        virtual_samples: virtual trajectories per PI-REPS update (paper: 1000).
        virtual_updates: PI-REPS updates per model fit, each on fresh virtual rollouts.
        kl_bound: ε of each PI-REPS update.
        weighting, use_features, dual_solver, dual_max_iterations, dual_tolerance,
            dual_check_tolerance: of the inner `PIREPS`.
        ridge: relative ridge of the model fit (per input, scale-free).
        time_bandwidth: std in steps of the kernel that lets step t's model use the
            transitions of steps t ± k (0: only its own).
        forgetting: γ ∈ (0, 1]: a batch collected k iterations ago weighs γ^k (1: all alike).
        model_noise_scale: the virtual process noise is this times the fit's residual std
            (0: the mean model only).
        state_margin: if set, virtual states are clipped to the range of the real states at
            each step, widened by this fraction of it (the model is valid only near its data);
            None: unbounded.
        saturate: clip ũ to the real actuators' torque limit before the model (and fit on
            the clipped controls); the limit is the real system's ``dynamics.torque_limit``.
        seed: of the virtual rollouts (the configs pass the run's ``seed``).
    """

    def __init__(
        self,
        *,
        initial_episodes: int = 25,
        num_samples: int = 5,
        virtual_samples: int = 1000,
        virtual_updates: int = 1,
        kl_bound: float = 0.9,
        weighting: str = "step",
        use_features: bool = True,
        dual_solver: str = "newton",
        dual_max_iterations: int = 200,
        dual_tolerance: float = 1e-8,
        dual_check_tolerance: float = 1e-6,
        ridge: float = 1e-6,
        time_bandwidth: float = 0.0,
        forgetting: float = 1.0,
        model_noise_scale: float = 1.0,
        state_margin: float | None = None,
        saturate: bool = True,
        seed: int = 0,
    ) -> None:
        check_int_at_least("initial_episodes", initial_episodes, 1)
        check_int_at_least("num_samples", num_samples, 1)
        check_int_at_least("virtual_samples", virtual_samples, 2)
        check_int_at_least("virtual_updates", virtual_updates, 1)
        check_non_negative("ridge", ridge)
        check_non_negative("time_bandwidth", time_bandwidth)
        check_positive("forgetting", forgetting)
        if forgetting > 1:
            raise ConfigError(f"forgetting must be in (0, 1], got {forgetting!r}")
        check_non_negative("model_noise_scale", model_noise_scale)
        if state_margin is not None:
            check_non_negative("state_margin", state_margin)
        check_bool("saturate", saturate)
        check_int_at_least("seed", seed, 0)
        self.pireps = PIREPS(  # checks kl_bound and the dual's settings
            num_samples=virtual_samples, kl_bound=kl_bound, weighting=weighting,
            use_features=use_features, dual_solver=dual_solver,
            dual_max_iterations=dual_max_iterations, dual_tolerance=dual_tolerance,
            dual_check_tolerance=dual_check_tolerance,
        )
        self.initial_episodes, self.num_samples = initial_episodes, num_samples
        self.virtual_samples, self.virtual_updates = virtual_samples, virtual_updates
        self.ridge, self.time_bandwidth, self.forgetting = float(ridge), float(time_bandwidth), float(forgetting)
        self.model_noise_scale, self.saturate, self.seed = float(model_noise_scale), saturate, seed
        self.state_margin = None if state_margin is None else float(state_margin)

    def rollouts_at(self, iteration: int) -> int:
        """Real trajectories the trainer collects at ``iteration`` (1-based)."""
        return self.initial_episodes if iteration == 1 else self.num_samples

    def init_state(self) -> ModelBasedState:
        return ModelBasedState(pireps=self.pireps.init_state())

    # ---- the model ----------------------------------------------------------------------

    def _limit(self, task: Task) -> torch.Tensor | None:
        return getattr(task.dynamics, "torque_limit", None) if self.saturate else None

    def _inputs(self, task: Task, controls: torch.Tensor) -> torch.Tensor:
        limit = self._limit(task)
        return controls if limit is None else torch.maximum(torch.minimum(controls, limit), -limit)

    def fit(self, task: Task, state: ModelBasedState) -> LinearModels:
        """The per-step models on the real buffer of ``state``, forgetting applied."""
        age = (state.batch.max() - state.batch).to(state.states.dtype)
        weights = self.forgetting**age
        return fit_linear_models(
            state.states, self._inputs(task, state.controls), sample_weights=weights,
            time_bandwidth=self.time_bandwidth, ridge=self.ridge,
        )

    def state_bounds(self, state: ModelBasedState) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per-step range of the real states, widened by ``state_margin``, each (T+1, n)."""
        if self.state_margin is None:
            return None
        low, high = state.states.amin(dim=1), state.states.amax(dim=1)
        pad = self.state_margin * (high - low)
        return low - pad, high + pad

    def prediction_error(self, task: Task, models: LinearModels, batch: Trajectories) -> dict[str, float]:
        """One-step errors of ``models`` on real transitions they were not fitted on."""
        x, x_next = batch.states[:-1], batch.states[1:]
        predicted = models.predict(x, self._inputs(task, batch.controls))
        error = (predicted - x_next).norm(dim=-1)  # (T, N)
        persistence = (x_next - x).norm(dim=-1)  # the error of predicting "no change"
        return {
            f"{MODEL_TAG}prediction_error": float(error.mean()),
            f"{MODEL_TAG}prediction_error_relative": float(error.mean() / persistence.mean().clamp_min(1e-12)),
        }

    # ---- the update ---------------------------------------------------------------------

    def update(
        self, task: Task, policy: Policy, trajectories: Trajectories, state: ModelBasedState
    ) -> tuple[ModelBasedState, dict[str, float]]:
        """Take the new real batch, refit the models, do the PI-REPS update(s) on virtual rollouts."""
        start = time.perf_counter()
        metrics: dict[str, float] = {}
        device = trajectories.states.device
        if state.num_real:
            state = replace(state, states=state.states.to(device), controls=state.controls.to(device),
                            batch=state.batch.to(device))
            metrics.update(self.prediction_error(task, self.fit(task, state), trajectories))
        state = append_batch(state, trajectories)
        models = self.fit(task, state)
        fitted = models.predict(state.states[:-1], self._inputs(task, state.controls))
        metrics[f"{MODEL_TAG}train_error"] = float((fitted - state.states[1:]).norm(dim=-1).mean())
        metrics[f"{MODEL_TAG}noise_std"] = float(torch.diagonal(models.noise_cov, dim1=-2, dim2=-1).sqrt().mean())
        metrics[f"{MODEL_TAG}real_episodes"] = float(state.num_real)
        metrics["time/model"] = time.perf_counter() - start
        pireps_state, updates = state.pireps, state.updates
        bounds = self.state_bounds(state)
        for _ in range(self.virtual_updates):
            generator = torch.Generator(device=device).manual_seed(
                self.seed * VIRTUAL_SEED_STRIDE + updates
            )
            dynamics = LearnedLinearDynamics(
                models, noise_scale=self.model_noise_scale, torque_limit=self._limit(task),
                generator=generator, dt=task.dynamics.dt, state_bounds=bounds,
            )
            virtual = rollout(VirtualTask(task, dynamics), policy, self.virtual_samples, generator=generator)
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
        return replace(state, states=trajectories.states, controls=trajectories.controls, batch=batch)
    batch = torch.full((num,), int(state.batch.max()) + 1, dtype=torch.int64, device=device)
    return replace(
        state,
        states=torch.cat([state.states, trajectories.states], dim=1),  # (T+1, M + N, n)
        controls=torch.cat([state.controls, trajectories.controls], dim=1),
        batch=torch.cat([state.batch, batch]),
    )
