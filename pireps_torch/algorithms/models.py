"""Model learners of model-based PI-REPS (docs/algorithm.md §4): what a learned model of the real
system must provide, and the two shipped ones.

`PIREPSModelBased` keeps the buffer of every real transition; each iteration it hands the
buffer to its `ModelLearner`, which fits a `LearnedModel`, and samples virtual trajectories
from the learner's `Dynamics` of that fit. A learner of your own (a Gaussian process, a
physics model with fitted parameters, …) implements `ModelLearner` and is selected like the
shipped ones, ``algorithm.model: {_target_: my_package.MyLearner, …}``.

- `LinearModelLearner` (the paper's): one linear-Gaussian model per time step
  (`pireps_torch.dynamics.learned.fit_linear_models`), old batches down-weighted by
  ``forgetting`` per iteration, neighbouring steps borrowed with ``time_bandwidth``.
- `EnsembleModelLearner`: one bootstrap ensemble of MLPs for all steps
  (`pireps_torch.dynamics.ensemble.fit_ensemble`), warm-started from the previous fit.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch

from pireps_torch.dynamics.ensemble import EnsembleDynamics, MLPEnsemble, fit_ensemble
from pireps_torch.dynamics.learned import (
    LearnedLinearDynamics,
    LinearModels,
    ModelDynamics,
    fit_linear_models,
)
from pireps_torch.tasks.base import Task
from pireps_torch.validation import (
    ConfigError,
    check_int_at_least,
    check_non_negative,
    check_positive,
)


@runtime_checkable
class LearnedModel(Protocol):
    """One fit of a model learner: a one-step predictor that stores as plain tensors."""

    def predict(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """The mean next states.

        Shapes: states (T, N, n) (x_0 … x_{T−1}), controls (T, N, m) → (T, N, n).
        """
        ...

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Plain tensors only (checkpointable with ``weights_only=True``)."""
        ...


@runtime_checkable
class ModelLearner(Protocol):
    """Fits a model of the real system to its transitions; everything model-based PI-REPS
    calls of the model.

    The controls a learner sees are the inputs of the real system: the total controls ũ,
    already saturated where the system saturates them.
    """

    def check_task(self, task: Task) -> None:
        """Raise `ConfigError` for a task this learner cannot model (before anything runs)."""
        ...

    def fit(
        self,
        states: torch.Tensor,
        controls: torch.Tensor,
        *,
        batch: torch.Tensor,
        previous: LearnedModel | None,
        generator: torch.Generator,
    ) -> LearnedModel:
        """The model of every real transition so far.

        Args:
            states: x_0 … x_T of the M real trajectories, (T+1, M, n).
            controls: the inputs ũ_t, (T, M, m).
            batch: the iteration (0, 1, …) that collected each trajectory, (M,) int64.
            previous: the last fit (a warm start), None at the first.
            generator: the fit's only randomness, on the device of ``states``.
        """
        ...

    def load(self, plain: dict[str, torch.Tensor]) -> LearnedModel:
        """The fit whose ``state_dict()`` is ``plain`` (a checkpoint's)."""
        ...

    def dynamics(
        self,
        model: LearnedModel,
        *,
        torque_limit: torch.Tensor | None,
        dt: float,
        state_bounds: tuple[torch.Tensor, torch.Tensor] | None,
        generator: torch.Generator,
    ) -> ModelDynamics:
        """The virtual system of ``model``, a `Dynamics` with its process noise from
        ``generator``; ũ clipped to ±``torque_limit`` and x_{t+1} to ``state_bounds``
        ((low, high), each (T+1, n)) as `ModelDynamics` does."""
        ...

    def noise_std(self, model: LearnedModel) -> float:
        """The mean std of the model's process noise (the ``model/noise_std`` metric)."""
        ...

    def held_out_metrics(
        self, model: LearnedModel, states: torch.Tensor, controls: torch.Tensor
    ) -> dict[str, float]:
        """Figures of the model on transitions it was not fitted on, beyond the prediction
        error the algorithm measures (e.g. an ensemble's disagreement); tagged ``model/``.

        Shapes: states (T+1, N, n), controls (T, N, m).
        """
        ...


class LinearModelLearner:
    """Time-varying linear-Gaussian models, one per step (the paper's model class).

    x_{t+1} ~ N(A_t x_t + B_t ũ_t + a_t, Σ_t) by weighted ridge ML
    (`pireps_torch.dynamics.learned.fit_linear_models`); the virtual process noise is
    N(0, s² Σ_t).

    Args:
        ridge: relative ridge of the fit (per input, scale-free).
        time_bandwidth: std in steps of the kernel that lets step t's model use the
            transitions of steps t ± k (0: only its own).
        forgetting: γ ∈ (0, 1]: a batch collected k iterations ago weighs γ^k (1: all alike).
        noise_scale: s ≥ 0, the virtual process noise in units of the fit's residual
            covariance (0: the mean model only).
    """

    def __init__(
        self,
        *,
        ridge: float = 1e-6,
        time_bandwidth: float = 0.0,
        forgetting: float = 1.0,
        noise_scale: float = 1.0,
    ) -> None:
        check_non_negative("ridge", ridge)
        check_non_negative("time_bandwidth", time_bandwidth)
        check_positive("forgetting", forgetting)
        if forgetting > 1:
            raise ConfigError(f"forgetting must be in (0, 1], got {forgetting!r}")
        check_non_negative("noise_scale", noise_scale)
        self.ridge, self.time_bandwidth = float(ridge), float(time_bandwidth)
        self.forgetting, self.noise_scale = float(forgetting), float(noise_scale)

    def constructor_arguments(self) -> dict[str, Any]:
        """The keyword arguments that construct this learner again (plain values)."""
        return {
            "ridge": self.ridge,
            "time_bandwidth": self.time_bandwidth,
            "forgetting": self.forgetting,
            "noise_scale": self.noise_scale,
        }

    def check_task(self, task: Task) -> None:
        """Any task: the linear models need nothing of it."""

    def fit(
        self,
        states: torch.Tensor,
        controls: torch.Tensor,
        *,
        batch: torch.Tensor,
        previous: LearnedModel | None,
        generator: torch.Generator,
    ) -> LinearModels:
        """Refit from scratch with the weights γ^age (``previous`` and ``generator`` unused)."""
        age = (batch.max() - batch).to(states.dtype)
        return fit_linear_models(
            states,
            controls,
            sample_weights=self.forgetting**age,
            time_bandwidth=self.time_bandwidth,
            ridge=self.ridge,
        )

    def load(self, plain: dict[str, torch.Tensor]) -> LinearModels:
        return LinearModels.from_state_dict(plain)

    def dynamics(
        self,
        model: LinearModels,
        *,
        torque_limit: torch.Tensor | None,
        dt: float,
        state_bounds: tuple[torch.Tensor, torch.Tensor] | None,
        generator: torch.Generator,
    ) -> LearnedLinearDynamics:
        return LearnedLinearDynamics(
            model,
            noise_scale=self.noise_scale,
            torque_limit=torque_limit,
            generator=generator,
            dt=dt,
            state_bounds=state_bounds,
        )

    def noise_std(self, model: LinearModels) -> float:
        return float(torch.diagonal(model.noise_cov, dim1=-2, dim2=-1).sqrt().mean())

    def held_out_metrics(
        self, model: LinearModels, states: torch.Tensor, controls: torch.Tensor
    ) -> dict[str, float]:
        return {}


class EnsembleModelLearner:
    """A bootstrap ensemble of MLPs, one model for all time steps
    (`pireps_torch.dynamics.ensemble`).

    Virtual trajectory i follows member i mod E for all its steps, plus process noise
    s × the residual RMS of each state entry.

    Args:
        members: E MLPs, each trained on its own bootstrap resample of the transitions.
        hidden: the width of both hidden layers.
        initial_steps: Adam minibatches of the first fit.
        steps: Adam minibatches of each later fit, warm-started from the previous weights.
        batch_size, learning_rate: of Adam.
        angle_dims: how many leading state entries are angles, encoded as (sin, cos)
            (a swing-up task's joint angles: its ``num_links``; the configs take that).
        noise_scale: s ≥ 0 (0: the members only).
    """

    def __init__(
        self,
        *,
        members: int = 5,
        hidden: int = 128,
        initial_steps: int = 2000,
        steps: int = 300,
        batch_size: int = 256,
        learning_rate: float = 1e-3,
        angle_dims: int = 0,
        noise_scale: float = 1.0,
    ) -> None:
        check_int_at_least("members", members, 1)
        check_int_at_least("hidden", hidden, 1)
        check_int_at_least("initial_steps", initial_steps, 1)
        check_int_at_least("steps", steps, 1)
        check_int_at_least("batch_size", batch_size, 1)
        check_positive("learning_rate", learning_rate)
        check_int_at_least("angle_dims", angle_dims, 0)
        check_non_negative("noise_scale", noise_scale)
        self.members, self.hidden = members, hidden
        self.initial_steps, self.steps = initial_steps, steps
        self.batch_size, self.learning_rate = batch_size, float(learning_rate)
        self.angle_dims, self.noise_scale = angle_dims, float(noise_scale)

    def constructor_arguments(self) -> dict[str, Any]:
        """The keyword arguments that construct this learner again (plain values)."""
        return {
            "members": self.members,
            "hidden": self.hidden,
            "initial_steps": self.initial_steps,
            "steps": self.steps,
            "batch_size": self.batch_size,
            "learning_rate": self.learning_rate,
            "angle_dims": self.angle_dims,
            "noise_scale": self.noise_scale,
        }

    def check_task(self, task: Task) -> None:
        """The angles must be state entries of the task."""
        if self.angle_dims > task.state_dim:
            raise ConfigError(
                f"angle_dims={self.angle_dims} exceeds the task's state_dim={task.state_dim}; "
                f"expected at most {task.state_dim}"
            )

    def fit(
        self,
        states: torch.Tensor,
        controls: torch.Tensor,
        *,
        batch: torch.Tensor,
        previous: LearnedModel | None,
        generator: torch.Generator,
    ) -> MLPEnsemble:
        """Train a fresh ensemble (``initial_steps``) or ``previous`` further (``steps``)."""
        if previous is not None and not isinstance(previous, MLPEnsemble):
            raise TypeError(
                f"an ensemble warm-starts from an MLPEnsemble, got {type(previous).__name__}"
            )
        return fit_ensemble(
            states,
            controls,
            generator=generator,
            previous=previous,
            members=self.members,
            hidden=self.hidden,
            steps=self.initial_steps if previous is None else self.steps,
            batch_size=self.batch_size,
            learning_rate=self.learning_rate,
            angle_dims=self.angle_dims,
        )

    def load(self, plain: dict[str, torch.Tensor]) -> MLPEnsemble:
        return MLPEnsemble.from_state_dict(plain)

    def dynamics(
        self,
        model: MLPEnsemble,
        *,
        torque_limit: torch.Tensor | None,
        dt: float,
        state_bounds: tuple[torch.Tensor, torch.Tensor] | None,
        generator: torch.Generator,
    ) -> EnsembleDynamics:
        return EnsembleDynamics(
            model,
            noise_scale=self.noise_scale,
            torque_limit=torque_limit,
            generator=generator,
            dt=dt,
            state_bounds=state_bounds,
        )

    def noise_std(self, model: MLPEnsemble) -> float:
        return float(model.residual_std.mean())

    def held_out_metrics(
        self, model: MLPEnsemble, states: torch.Tensor, controls: torch.Tensor
    ) -> dict[str, float]:
        """``disagreement``: the members' spread about their mean next state (mean norm of
        the standard deviation), which grows where the model has seen few data."""
        x = states[:-1]
        members = model.predict_members(
            x.reshape(-1, x.shape[-1]), controls.reshape(-1, controls.shape[-1])
        )
        spread = members.std(dim=0, correction=0)  # 0 for a single member, not NaN
        return {"disagreement": float(spread.norm(dim=-1).mean())}
