"""Model-based PI-REPS (ALGORITHM.md §4; paper §4.1, Fig. 4b).

The real trajectories only train the models; the policy learns from virtual ones. Each
iteration the trainer hands over the newest real batch (``rollouts_at``: ``initial_episodes``
at iteration 1, ``num_samples`` after), and `PIREPSModelBased.update`

1. measures the last fit's one-step prediction error on that batch (held out: it has not
   joined the training data yet; ``model/…`` metrics),
2. adds it to the buffer of all real transitions and refits the model: with
   ``model="linear"`` (the paper's) one linear-Gaussian model per time step
   (`pireps_torch.dynamics.learned.fit_linear_models`), old batches down-weighted by
   ``forgetting`` per iteration, neighbouring steps borrowed with ``time_bandwidth``; with
   ``model="ensemble"`` one bootstrap ensemble of MLPs for all steps
   (`pireps_torch.dynamics.ensemble.fit_ensemble`), warm-started from the previous fit,
3. ``virtual_updates`` times: samples ``virtual_samples`` trajectories from the models with
   the current policy and does one PI-REPS update on them (a composed `PIREPS`).

Everything the next update needs, the real buffer and the ensemble's weights included, lives
in `ModelBasedState`, so a checkpoint resumes the run exactly. Virtual randomness comes from
``seed`` and the update count only, the ensemble's training randomness from ``seed`` and the
number of fits.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from pireps_torch.algorithms.pireps import PIREPS, PIREPSState
from pireps_torch.dynamics.base import clip_torque
from pireps_torch.dynamics.ensemble import EnsembleDynamics, MLPEnsemble, fit_ensemble
from pireps_torch.dynamics.learned import (
    LearnedLinearDynamics,
    LinearModels,
    ModelDynamics,
    fit_linear_models,
)
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import Trajectories, rollout
from pireps_torch.tasks.base import Task
from pireps_torch.validation import (
    ConfigError,
    check_bool,
    check_choice,
    check_int_at_least,
    check_non_negative,
    check_positive,
)

# The model's metrics (TensorBoard group "model").
MODEL_TAG = "model/"
# Virtual rollouts draw from seed · this + update count: far from any other stream.
VIRTUAL_SEED_STRIDE = 1_000_033
# The ensemble's k-th fit draws from seed · VIRTUAL_SEED_STRIDE + this + k.
FIT_SEED_OFFSET = 2**40
MODELS = ("linear", "ensemble")


@dataclass(frozen=True)
class ModelBasedState:
    """What model-based PI-REPS carries between iterations (all plain, checkpointable).

    Attributes:
        states: x_0 … x_T of every real trajectory so far, (T+1, M, n); empty before the first.
        controls: their total controls ũ_t, (T, M, m).
        batch: the iteration that collected each trajectory, (M,) int64.
        updates: PI-REPS updates done so far (the virtual stream's counter).
        model: the last fit as plain tensors (`LinearModels.state_dict` or
            `MLPEnsemble.state_dict`); empty before the first. The next update measures its
            held-out error with it, and the ensemble's next fit starts from it.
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
    """The real task with its dynamics replaced by a model: same x_0, rewards, noise and λ."""

    def __init__(self, task: Task, dynamics: Any) -> None:
        self._task, self.dynamics = task, dynamics

    def __getattr__(self, name: str) -> Any:
        return getattr(self._task, name)


class PIREPSModelBased:
    """PI-REPS on virtual rollouts from a learned model of the system.

    Args:
        initial_episodes: real trajectories before the first update (paper: 25).
        num_samples: real trajectories per later iteration (paper: 5); the trainer's N.
        virtual_samples: virtual trajectories per PI-REPS update (paper: 1000).
        virtual_updates: PI-REPS updates per model fit, each on fresh virtual rollouts.
        kl_bound: ε of each PI-REPS update.
        weighting, use_features, dual_solver, dual_max_iterations, dual_tolerance,
            dual_check_tolerance: of the inner `PIREPS`.
        model: "linear" (the paper's time-varying linear-Gaussian models) or "ensemble" (a
            bootstrap ensemble of MLPs for all steps, `pireps_torch.dynamics.ensemble`).
        ridge: relative ridge of the model fit (per input, scale-free).
        time_bandwidth: std in steps of the kernel that lets step t's model use the
            transitions of steps t ± k (0: only its own).
        forgetting: γ ∈ (0, 1]: a batch collected k iterations ago weighs γ^k (1: all alike).
        model_noise_scale: the virtual process noise is this times the fit's residual std
            (0: the mean model, or the ensemble's members, only).
        state_margin: if set, virtual states are clipped to the range of the real states at
            each step, widened by this fraction of it (the model is valid only near its data);
            None: unbounded.
        saturate: clip ũ to the real actuators' torque limit before the model (and fit on
            the clipped controls); the limit is the real system's ``dynamics.torque_limit``.
        seed: of the virtual rollouts and the ensemble's training (the configs pass the
            run's ``seed``).
        ensemble_members, ensemble_hidden: E and the hidden width of the ensemble.
        ensemble_initial_steps, ensemble_steps: Adam minibatches of its first fit and of
            each later one (warm-started from the previous weights).
        ensemble_batch_size, ensemble_learning_rate: of Adam.
        angle_dims: leading state entries the ensemble sees as (sin, cos); None: the task's
            joint angles (``dynamics.num_links`` of an n-link pendulum, else 0).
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
        model: str = "linear",
        ridge: float = 1e-6,
        time_bandwidth: float = 0.0,
        forgetting: float = 1.0,
        model_noise_scale: float = 1.0,
        state_margin: float | None = None,
        saturate: bool = True,
        seed: int = 0,
        ensemble_members: int = 5,
        ensemble_hidden: int = 128,
        ensemble_initial_steps: int = 2000,
        ensemble_steps: int = 300,
        ensemble_batch_size: int = 256,
        ensemble_learning_rate: float = 1e-3,
        angle_dims: int | None = None,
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
        check_choice("model", model, MODELS)
        if model == "ensemble" and (time_bandwidth != 0 or forgetting != 1):
            raise ConfigError(
                "time_bandwidth and forgetting apply to model=linear only; model=ensemble fits "
                f"one model to all steps and batches alike (got time_bandwidth={time_bandwidth!r}, "
                f"forgetting={forgetting!r}; expected 0 and 1)"
            )
        check_int_at_least("ensemble_members", ensemble_members, 1)
        check_int_at_least("ensemble_hidden", ensemble_hidden, 1)
        check_int_at_least("ensemble_initial_steps", ensemble_initial_steps, 1)
        check_int_at_least("ensemble_steps", ensemble_steps, 1)
        check_int_at_least("ensemble_batch_size", ensemble_batch_size, 1)
        check_positive("ensemble_learning_rate", ensemble_learning_rate)
        if angle_dims is not None:
            check_int_at_least("angle_dims", angle_dims, 0)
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
        self.model = model
        self.ensemble_members, self.ensemble_hidden = ensemble_members, ensemble_hidden
        self.ensemble_initial_steps, self.ensemble_steps = ensemble_initial_steps, ensemble_steps
        self.ensemble_batch_size = ensemble_batch_size
        self.ensemble_learning_rate = float(ensemble_learning_rate)
        self.angle_dims = angle_dims

    def rollouts_at(self, iteration: int) -> int:
        """Real trajectories the trainer collects at ``iteration`` (1-based)."""
        return self.initial_episodes if iteration == 1 else self.num_samples

    def init_state(self) -> ModelBasedState:
        return ModelBasedState(pireps=self.pireps.init_state())

    # ---- the model ----------------------------------------------------------------------

    def _limit(self, task: Task) -> torch.Tensor | None:
        return getattr(task.dynamics, "torque_limit", None) if self.saturate else None

    def _inputs(self, task: Task, controls: torch.Tensor) -> torch.Tensor:
        return clip_torque(controls, self._limit(task))

    def fit(self, task: Task, state: ModelBasedState) -> LinearModels | MLPEnsemble:
        """The model of the real buffer of ``state``: linear models refitted with forgetting,
        or the ensemble trained further from ``state.model`` (fresh if that is empty)."""
        inputs = self._inputs(task, state.controls)
        if self.model == "ensemble":
            fits = int(state.batch.max())  # 0 at the first fit
            generator = torch.Generator(device=state.states.device).manual_seed(
                self.seed * VIRTUAL_SEED_STRIDE + FIT_SEED_OFFSET + fits
            )
            previous = MLPEnsemble.from_state_dict(state.model) if state.model else None
            return fit_ensemble(
                state.states, inputs, generator=generator, previous=previous,
                members=self.ensemble_members, hidden=self.ensemble_hidden,
                steps=self.ensemble_initial_steps if previous is None else self.ensemble_steps,
                batch_size=self.ensemble_batch_size, learning_rate=self.ensemble_learning_rate,
                angle_dims=self._angle_dims(task),
            )
        age = (state.batch.max() - state.batch).to(state.states.dtype)
        weights = self.forgetting**age
        return fit_linear_models(
            state.states, inputs, sample_weights=weights,
            time_bandwidth=self.time_bandwidth, ridge=self.ridge,
        )

    def check_task(self, task: Task) -> None:
        """Refuse a task the model cannot be fitted to, before anything runs (the trainer
        calls this in `check_compatible`)."""
        if self.model == "ensemble" and self._angle_dims(task) > task.state_dim:
            raise ConfigError(
                f"angle_dims={self._angle_dims(task)} exceeds the task's state_dim={task.state_dim}; "
                f"expected at most {task.state_dim} (null: the task's joint angles)"
            )

    def _angle_dims(self, task: Task) -> int:
        if self.angle_dims is not None:
            return self.angle_dims
        return int(getattr(task.dynamics, "num_links", 0))

    def current_model(self, state: ModelBasedState) -> LinearModels | MLPEnsemble:
        """The model the last update fitted (stored in ``state.model``)."""
        kind = MLPEnsemble if self.model == "ensemble" else LinearModels
        return kind.from_state_dict(state.model)

    def dynamics(
        self, task: Task, model: LinearModels | MLPEnsemble,
        bounds: tuple[torch.Tensor, torch.Tensor] | None, generator: torch.Generator,
    ) -> ModelDynamics:
        """The virtual system of ``model``, with the configured noise and saturation, and
        ``bounds`` (`state_bounds`) on its states."""
        kwargs = {
            "noise_scale": self.model_noise_scale, "torque_limit": self._limit(task),
            "generator": generator, "dt": task.dynamics.dt, "state_bounds": bounds,
        }
        if isinstance(model, MLPEnsemble):
            return EnsembleDynamics(model, **kwargs)
        return LearnedLinearDynamics(model, **kwargs)

    def state_bounds(self, state: ModelBasedState) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per-step range of the real states, widened by ``state_margin``, each (T+1, n)."""
        if self.state_margin is None:
            return None
        low, high = state.states.amin(dim=1), state.states.amax(dim=1)
        pad = self.state_margin * (high - low)
        return low - pad, high + pad

    def prediction_error(
        self, task: Task, model: LinearModels | MLPEnsemble, batch: Trajectories
    ) -> dict[str, float]:
        """One-step errors of ``model`` on real transitions it was not fitted on.

        For the ensemble the prediction is the members' mean, and ``model/disagreement`` is
        the members' spread about it (mean norm of the standard deviation), which grows
        where the model has seen few data.
        """
        x, x_next = batch.states[:-1], batch.states[1:]
        inputs = self._inputs(task, batch.controls)
        metrics = {}
        if isinstance(model, MLPEnsemble):
            members = model.predict_members(x.reshape(-1, x.shape[-1]), inputs.reshape(-1, inputs.shape[-1]))
            predicted = members.mean(dim=0).reshape(x.shape)
            spread = members.std(dim=0, correction=0)  # 0 for a single member, not NaN
            metrics[f"{MODEL_TAG}disagreement"] = float(spread.norm(dim=-1).mean())
        else:
            predicted = model.predict(x, inputs)
        error = (predicted - x_next).norm(dim=-1)  # (T, N)
        persistence = (x_next - x).norm(dim=-1)  # the error of predicting "no change"
        return {
            f"{MODEL_TAG}prediction_error": float(error.mean()),
            f"{MODEL_TAG}prediction_error_relative": float(error.mean() / persistence.mean().clamp_min(1e-12)),
            **metrics,
        }

    def _train_metrics(self, task: Task, model: LinearModels | MLPEnsemble, state: ModelBasedState) -> dict[str, float]:
        x, x_next = state.states[:-1], state.states[1:]
        inputs = self._inputs(task, state.controls)
        if isinstance(model, MLPEnsemble):
            fitted, noise_std = model.predict_mean(x, inputs), model.residual_std.mean()
        else:
            fitted = model.predict(x, inputs)
            noise_std = torch.diagonal(model.noise_cov, dim1=-2, dim2=-1).sqrt().mean()
        return {
            f"{MODEL_TAG}train_error": float((fitted - x_next).norm(dim=-1).mean()),
            f"{MODEL_TAG}noise_std": float(noise_std),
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
                            batch=state.batch.to(device), model={k: v.to(device) for k, v in state.model.items()})
            metrics.update(self.prediction_error(task, self.current_model(state), trajectories))
        state = append_batch(state, trajectories)
        model = self.fit(task, state)
        state = replace(state, model=model.state_dict())
        metrics.update(self._train_metrics(task, model, state))
        metrics[f"{MODEL_TAG}real_episodes"] = float(state.num_real)
        metrics["time/model"] = time.perf_counter() - start
        pireps_state, updates = state.pireps, state.updates
        bounds = self.state_bounds(state)
        for _ in range(self.virtual_updates):
            generator = torch.Generator(device=device).manual_seed(
                self.seed * VIRTUAL_SEED_STRIDE + updates
            )
            dynamics = self.dynamics(task, model, bounds, generator)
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
