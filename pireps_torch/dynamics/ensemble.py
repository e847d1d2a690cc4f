"""A learned global model of a system: a bootstrap ensemble of MLPs (docs/algorithm.md §4).

The per-step linear models of `pireps_torch.dynamics.learned` are the paper's model class;
on the double-link swing-up at σ_w = √0.5 they cannot fit the spread of the states (held-out
one-step error ≈ 1.15, docs/model_based.md). This module is the alternative that reaches the
paper's Fig. 4b claim: one model for all time steps,

    x_{t+1} = x_t + Δ_e(φ(x_t, sat(ũ_t))),   e = 1 … E,

where φ encodes the joint angles as (sin q, cos q) (a pendulum's dynamics are periodic in
them) and appends the other state entries and the controls, and each Δ_e is a two-hidden-layer
MLP trained on its own bootstrap resample of every real transition (the ensembles of PETS,
Chua et al. 2018, and MBPO, Janner et al. 2019). Inputs and outputs are standardised on the
data of each fit; the members' weights are batched into (E, ·, ·) tensors, so the whole
ensemble trains and predicts in one batched matrix product per layer.

In a virtual rollout trajectory i follows member i mod E for all its steps (the
"trajectory sampling" of PETS): the spread between members, which grows where the data are
thin, reaches the path values and PI-REPS does not trust what only one member predicts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from pireps_torch.dynamics.learned import ModelDynamics
from pireps_torch.gaussian import standard_normal

# The names of the batched weights, in forward order: (E, d_in, h), (E, 1, h), …
WEIGHT_NAMES = ("w1", "b1", "w2", "b2", "w3", "b3")
_STAT_NAMES = ("input_mean", "input_std", "output_mean", "output_std", "residual_std")


def encode_inputs(states: torch.Tensor, controls: torch.Tensor, angle_dims: int) -> torch.Tensor:
    """φ(x, ũ) = (sin x[:k], cos x[:k], x[k:], ũ) for the first k = ``angle_dims`` entries.

    Shapes: states (..., n), controls (..., m) → (..., n + k + m).
    """
    angles = states[..., :angle_dims]
    return torch.cat([angles.sin(), angles.cos(), states[..., angle_dims:], controls], dim=-1)


@dataclass(frozen=True)
class MLPEnsemble:
    """E MLPs Δ_e(φ(x, ũ)) ≈ x_{t+1} − x_t, weights batched over the members.

    Attributes:
        weights: ``WEIGHT_NAMES`` → float32 tensors, w (E, d_in, d_out), b (E, 1, d_out).
        input_mean, input_std: the standardisation of φ, (d_in,).
        output_mean, output_std: the standardisation of Δx, (n,).
        residual_std: the RMS training residual of each state entry over members, (n,),
            in the dtype of the states (the virtual process noise, if any).
        angle_dims: how many leading state entries are angles (`encode_inputs`).
    """

    weights: dict[str, torch.Tensor]
    input_mean: torch.Tensor
    input_std: torch.Tensor
    output_mean: torch.Tensor
    output_std: torch.Tensor
    residual_std: torch.Tensor
    angle_dims: int

    @property
    def members(self) -> int:
        return self.weights["w1"].shape[0]

    def _forward(self, features: torch.Tensor) -> torch.Tensor:
        """Standardised Δx of each member for standardised inputs (E, B, d_in) → (E, B, n)."""
        return _mlp(self.weights, features)

    def _standardise(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        features = encode_inputs(states, controls, self.angle_dims).to(self.input_mean.dtype)
        return (features - self.input_mean) / self.input_std

    def _delta(self, standardised_output: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return (standardised_output * self.output_std + self.output_mean).to(like.dtype)

    @torch.no_grad()
    def predict_members(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """Every member's x_{t+1} for the same inputs: (B, n), (B, m) → (E, B, n)."""
        features = self._standardise(states, controls).expand(self.members, -1, -1)
        return states + self._delta(self._forward(features), states)

    @torch.no_grad()
    def predict_mean(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """The members' mean x_{t+1}: (..., n), (..., m) → (..., n)."""
        shape = states.shape
        flat = self.predict_members(
            states.reshape(-1, shape[-1]), controls.reshape(-1, controls.shape[-1])
        )
        return flat.mean(dim=0).reshape(shape)

    def predict(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """The members' mean x_{t+1} (the `LearnedModel` prediction): (..., n), (..., m) → (..., n)."""
        return self.predict_mean(states, controls)

    @torch.no_grad()
    def predict_assigned(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """x_{t+1} with sample i of the batch following member i mod E: (B, n), (B, m) → (B, n)."""
        num, members = states.shape[0], self.members
        features = self._standardise(states, controls)
        pad = (-num) % members
        if pad:  # rows of zeros up to a multiple of E; their predictions are dropped
            features = torch.cat([features, features.new_zeros(pad, features.shape[-1])])
        # Row j·E + e of the padded batch goes to member e.
        grouped = features.reshape(-1, members, features.shape[-1]).transpose(0, 1)  # (E, B/E, d)
        output = self._forward(grouped).transpose(0, 1).reshape(-1, states.shape[-1])[:num]
        return states + self._delta(output, states)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Plain tensors only (checkpointable with ``weights_only=True``)."""
        stats = {name: getattr(self, name) for name in _STAT_NAMES}
        return {**self.weights, **stats, "angle_dims": torch.tensor(self.angle_dims)}

    @classmethod
    def from_state_dict(cls, plain: dict[str, torch.Tensor]) -> MLPEnsemble:
        missing = [k for k in (*WEIGHT_NAMES, *_STAT_NAMES, "angle_dims") if k not in plain]
        if missing:
            raise ValueError(
                f"an MLPEnsemble state needs the entries {missing}, it has {sorted(plain)}"
            )
        return cls(
            weights={k: plain[k] for k in WEIGHT_NAMES},
            **{k: plain[k] for k in _STAT_NAMES},
            angle_dims=int(plain["angle_dims"]),
        )


def _mlp(weights: dict[str, torch.Tensor], features: torch.Tensor) -> torch.Tensor:
    hidden = torch.nn.functional.silu(torch.baddbmm(weights["b1"], features, weights["w1"]))
    hidden = torch.nn.functional.silu(torch.baddbmm(weights["b2"], hidden, weights["w2"]))
    return torch.baddbmm(weights["b3"], hidden, weights["w3"])


def init_weights(
    *, members: int, d_in: int, hidden: int, d_out: int, generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """Fresh float32 weights: w ~ N(0, 1/fan_in), b = 0, for each of the E members."""
    device = generator.device
    weights = {}
    for index, (fan_in, fan_out) in enumerate(
        ((d_in, hidden), (hidden, hidden), (hidden, d_out)), 1
    ):
        weights[f"w{index}"] = torch.randn(
            members, fan_in, fan_out, generator=generator, device=device
        ) / math.sqrt(fan_in)
        weights[f"b{index}"] = torch.zeros(members, 1, fan_out, device=device)
    return weights


def fit_ensemble(
    states: torch.Tensor,
    controls: torch.Tensor,
    *,
    generator: torch.Generator,
    previous: MLPEnsemble | None = None,
    members: int = 5,
    hidden: int = 128,
    steps: int = 2000,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    angle_dims: int = 0,
) -> MLPEnsemble:
    """Train the ensemble on every transition of M real trajectories (module docstring).

    Each member minimises the mean squared standardised error of Δx on its own bootstrap
    resample with Adam (a fresh optimiser per fit, cosine decay of the step size to a tenth)
    for ``steps`` minibatches of ``batch_size``; training is in float32.

    Args:
        states: x_0 … x_T, shape (T+1, M, n).
        controls: the inputs ũ_t the model sees (already saturated if the system saturates),
            shape (T, M, m).
        generator: the only randomness (initial weights, bootstrap, minibatches); on the
            device of ``states``, where training runs.
        previous: warm start from these weights (members, hidden and angle_dims must match);
            None starts from fresh ones.
        members, hidden: E and the width of both hidden layers.
        steps, batch_size, learning_rate: of Adam.
        angle_dims: leading state entries encoded as (sin, cos).

    Returns:
        The trained `MLPEnsemble`.
    """
    n, m = states.shape[-1], controls.shape[-1]
    if controls.shape[:2] != (states.shape[0] - 1, states.shape[1]):
        raise ValueError(
            f"controls must have shape (T={states.shape[0] - 1}, M={states.shape[1]}, m), "
            f"got {tuple(controls.shape)}"
        )
    if not 0 <= angle_dims <= n:
        raise ValueError(f"angle_dims must be in [0, {n}] for {n} state entries, got {angle_dims}")
    if (states.shape[0] - 1) * states.shape[1] < 2:
        raise ValueError(
            f"fit_ensemble needs at least 2 transitions to standardise its data, got "
            f"T={states.shape[0] - 1} x M={states.shape[1]}"
        )
    if generator.device != states.device:
        raise ValueError(
            f"the generator is on {generator.device} but the data are on {states.device}; "
            "training runs where the data are"
        )
    x = states[:-1].reshape(-1, n)
    features = encode_inputs(x, controls.reshape(-1, m), angle_dims).float()
    delta = (states[1:] - states[:-1]).reshape(-1, n).float()
    input_mean, input_std = features.mean(0), features.std(0).clamp_min(1e-6)
    output_mean, output_std = delta.mean(0), delta.std(0).clamp_min(1e-6)
    inputs, targets = (features - input_mean) / input_std, (delta - output_mean) / output_std
    if previous is None:
        weights = init_weights(
            members=members, d_in=inputs.shape[-1], hidden=hidden, d_out=n, generator=generator
        )
    else:
        shape = tuple(previous.weights["w1"].shape)
        if shape != (members, inputs.shape[-1], hidden) or previous.angle_dims != angle_dims:
            raise ValueError(
                f"cannot warm-start from an ensemble of shape {shape} with angle_dims={previous.angle_dims}; "
                f"this fit has {(members, inputs.shape[-1], hidden)} and angle_dims={angle_dims}"
            )
        weights = {k: v.detach().clone() for k, v in previous.weights.items()}
    count = inputs.shape[0]
    device = generator.device
    bootstrap = torch.randint(0, count, (members, count), generator=generator, device=device)
    with torch.enable_grad():
        params = [weights[k].requires_grad_() for k in WEIGHT_NAMES]
        optimiser = torch.optim.Adam(params, lr=learning_rate)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimiser, steps, eta_min=0.1 * learning_rate
        )
        for _ in range(steps):
            draw = torch.randint(
                0, count, (members, batch_size), generator=generator, device=device
            )
            rows = torch.gather(bootstrap, 1, draw)  # (E, batch): each member's own resample
            loss = (_mlp(weights, inputs[rows]) - targets[rows]).square().mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
    weights = {k: v.detach() for k, v in weights.items()}
    with torch.no_grad():
        residual = _mlp(weights, inputs.expand(members, -1, -1)) * output_std - (
            delta - output_mean
        )
        residual_std = residual.square().mean(dim=(0, 1)).sqrt().to(states.dtype)
    if not bool(torch.isfinite(residual_std).all()):
        raise FloatingPointError(
            "the ensemble fit diverged (non-finite residuals); lower the learning_rate of the ensemble learner"
        )
    return MLPEnsemble(
        weights=weights,
        input_mean=input_mean,
        input_std=input_std,
        output_mean=output_mean,
        output_std=output_std,
        residual_std=residual_std,
        angle_dims=angle_dims,
    )


class EnsembleDynamics(ModelDynamics):
    """An `MLPEnsemble` as a `Dynamics`: sample i of a batch follows member i mod E.

    Args:
        ensemble: the fit (`fit_ensemble`).
        noise_scale: s ≥ 0: each step adds N(0, s² diag(residual_std²)) (0: the members only).
        torque_limit, generator, dt, state_bounds: as `LearnedLinearDynamics`.
    """

    def __init__(
        self,
        ensemble: MLPEnsemble,
        *,
        noise_scale: float = 0.0,
        torque_limit: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        dt: float = 1.0,
        state_bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        super().__init__(
            state_dim=ensemble.output_mean.shape[0],
            action_dim=ensemble.input_mean.shape[0]
            - ensemble.output_mean.shape[0]
            - ensemble.angle_dims,
            noise_scale=noise_scale,
            torque_limit=torque_limit,
            generator=generator,
            dt=dt,
            state_bounds=state_bounds,
        )
        self.ensemble = ensemble

    def _next(
        self, t: int, x: torch.Tensor, u: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        shape = x.shape
        x_next = self.ensemble.predict_assigned(
            x.reshape(-1, shape[-1]), u.reshape(-1, u.shape[-1])
        ).reshape(shape)
        if self.noise_scale > 0:
            noise = standard_normal(shape, generator=generator, dtype=x.dtype, device=x.device)
            x_next = x_next + self.noise_scale * self.ensemble.residual_std * noise
        return x_next
