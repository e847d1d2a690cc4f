"""A cart-pole swing-up written outside the package: a task of your own for pireps_torch.

A cart on a rail carries a pole on a frictionless pivot. A horizontal force on the cart must
swing the pole up from hanging down and hold it upright near the middle of the rail. The
file shows the two protocols a task needs (docs/custom_tasks.md):

- `CartPoleDynamics` follows `pireps_torch.dynamics.Dynamics`: a batched map
  x_{t+1} = F(x_t, ũ_t) of the *total* control ũ = u + ε, with the force limit applied
  inside F (docs/algorithm.md §1), so the likelihood ratios of the rollouts stay exact.
- `CartPoleTask` follows `pireps_torch.tasks.Task`: dynamics, horizon, λ, Σ_ε, the x_0
  distribution, the reward, and its own evaluation figures (`upright_error`,
  `success_rate`, `cart_offset`). It inherits `pireps_torch.tasks.TaskDefaults` for the
  rest: ``saturate`` (the dynamics' force limit), ``state_dim``/``action_dim`` (the
  dynamics'), ``clip_command = False`` and its own description for checkpoints.

State x = (p, θ, ṗ, θ̇): cart position (m), pole angle (rad, 0 upright, π hanging down,
positive clockwise seen from the front, so the pole's tip is at (p + l sin θ, l cos θ)),
and their velocities. Action: the force on the cart (N).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from pireps_torch.dynamics.base import clip_torque
from pireps_torch.tasks import TaskDefaults, control_noise_cov, resolve_dtype
from pireps_torch.validation import check_non_negative, check_positive, check_positive_int

if TYPE_CHECKING:
    from pireps_torch.rollout import Trajectories


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """θ mapped to (−π, π]: the pole's angle from upright, whichever way it swung up."""
    return torch.atan2(torch.sin(theta), torch.cos(theta))


class CartPoleDynamics:
    """Cart-pole with a point mass on a massless pole, semi-implicit Euler with substeps.

    Lagrange's equations with q = (p, θ), pole length l, cart mass M, pole mass m:

        [M + m      m l cos θ] [p̈]   [f + m l θ̇² sin θ − b_p ṗ]
        [m l cos θ  m l²     ] [θ̈] = [m g l sin θ − b_θ θ̇     ]

    with f = clip(ũ, −force_limit, force_limit), the saturation inside F.

    Args:
        cart_mass, pole_mass: M, m (kg).
        pole_length: l, pivot to the pole's mass (m).
        force_limit: |f| limit (N).
        cart_friction, pole_friction: viscous b_p (N·s/m), b_θ (N·m·s).
        dt: control step (s); the force is held over it.
        substeps: semi-implicit Euler steps of dt / substeps per control step.
        dtype, device: of the constant tensors (states must match).
    """

    state_dim = 4
    action_dim = 1

    def __init__(
        self,
        *,
        cart_mass: float,
        pole_mass: float,
        pole_length: float,
        force_limit: float,
        cart_friction: float,
        pole_friction: float,
        dt: float,
        substeps: int,
        gravity: float = 9.81,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        self.cart_mass, self.pole_mass, self.pole_length = cart_mass, pole_mass, pole_length
        self.cart_friction, self.pole_friction, self.gravity = cart_friction, pole_friction, gravity
        self.dt, self.substeps = float(dt), int(substeps)
        kw = {"dtype": resolve_dtype(dtype), "device": torch.device(device)}
        # The actuator limit, (m,) = (1,); `step` clips ũ to it (the Dynamics protocol's
        # torque_limit; None would mean no saturation). TaskDefaults.saturate reads it.
        self.torque_limit = torch.tensor([float(force_limit)], **kw)

    def step(
        self,
        t: int,
        x: torch.Tensor,
        u: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """x_{t+1} from x_t (..., 4) and the total control ũ_t (..., 1), saturated here.

        ``t`` and ``generator`` are part of the protocol; this system is time-invariant and
        deterministic given ũ, so it uses neither.
        """
        force = clip_torque(u, self.torque_limit)[..., 0]  # sat(ũ), (...,)
        M, m, length, g = self.cart_mass, self.pole_mass, self.pole_length, self.gravity
        h = self.dt / self.substeps
        p, theta, p_dot, theta_dot = x.unbind(-1)
        for _ in range(self.substeps):
            sin, cos = torch.sin(theta), torch.cos(theta)
            # The 2×2 mass matrix solved in closed form; its determinant m l² (M + m sin² θ) > 0.
            rhs_p = force + m * length * theta_dot**2 * sin - self.cart_friction * p_dot
            rhs_theta = m * g * length * sin - self.pole_friction * theta_dot
            det = m * length**2 * (M + m * sin**2)
            p_acc = (m * length**2 * rhs_p - m * length * cos * rhs_theta) / det
            theta_acc = ((M + m) * rhs_theta - m * length * cos * rhs_p) / det
            p_dot = p_dot + h * p_acc
            theta_dot = theta_dot + h * theta_acc
            p = p + h * p_dot
            theta = theta + h * theta_dot
        return torch.stack((p, theta, p_dot, theta_dot), dim=-1)


class CartPoleTask(TaskDefaults):
    """Swing the pole up from hanging down and hold it upright near the rail's centre.

    Reward on the last ``reward_steps`` states: −(w_p p² + w_θ θ² + w_v θ̇²), zero before.
    As in the paper's swing-up the angle is not wrapped: the target is the one upright
    position θ = 0, reached by swinging one way. (With a wrapped angle θ = ±2π would be as
    good, two solutions that a unimodal policy fitted to both would average.) x_0: p, ṗ, θ̇
    uniform in ±``initial_spread``, θ uniform in π ± ``initial_spread``.

    Evaluation figures (`metrics`): ``upright_error``, the mean over rollouts of the RMS of
    the pole's angle from upright (wrapped to (−π, π]) over the rewarded states (rad); ``success_rate``, the share of
    rollouts whose RMS is below ``success_threshold`` with the cart inside ±``rail_limit``
    at every rewarded state; ``cart_offset``, the mean over rollouts of the RMS cart
    position over the rewarded states (m).

    Args:
        cart_mass, pole_mass, pole_length, force_limit, cart_friction, pole_friction:
            of `CartPoleDynamics`.
        dt: control step (s). horizon: T control steps. substeps: per control step.
        noise_std: σ_w, Wiener-noise std per √s of the force; Σ_ε = σ_w²/dt · I.
        temperature: λ.
        angle_weight, position_weight, velocity_weight: w_θ, w_p, w_v.
        reward_steps: how many final states are rewarded.
        initial_spread: half-width of the uniform x_0 spread.
        success_threshold: RMS angle (rad) below which a rollout counts as upright.
        rail_limit: |p| (m) a successful rollout keeps to over the rewarded states.
        dtype, device: of every tensor of the task.
    """

    def __init__(
        self,
        *,
        cart_mass: float = 1.0,
        pole_mass: float = 0.5,
        pole_length: float = 0.6,
        force_limit: float = 20.0,
        cart_friction: float = 0.1,
        pole_friction: float = 0.01,
        dt: float = 0.05,
        horizon: int = 80,
        substeps: int = 5,
        noise_std: float = 0.5,
        temperature: float = 1.0,
        angle_weight: float = 1000.0,
        position_weight: float = 100.0,
        velocity_weight: float = 10.0,
        reward_steps: int = 30,
        initial_spread: float = 0.05,
        success_threshold: float = 0.1,
        rail_limit: float = 1.0,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        for name, value in (
            ("cart_mass", cart_mass),
            ("pole_mass", pole_mass),
            ("pole_length", pole_length),
            ("force_limit", force_limit),
            ("dt", dt),
            ("noise_std", noise_std),
            ("temperature", temperature),
            ("success_threshold", success_threshold),
            ("rail_limit", rail_limit),
        ):
            check_positive(name, value)
        for name, value in (
            ("cart_friction", cart_friction),
            ("pole_friction", pole_friction),
            ("angle_weight", angle_weight),
            ("position_weight", position_weight),
            ("velocity_weight", velocity_weight),
            ("initial_spread", initial_spread),
        ):
            check_non_negative(name, value)
        check_positive_int("horizon", horizon)
        check_positive_int("substeps", substeps)
        check_positive_int("reward_steps", reward_steps)
        if reward_steps > horizon + 1:
            raise ValueError(
                f"reward_steps must be <= horizon + 1 = {horizon + 1}, got {reward_steps}"
            )
        kw = {"dtype": resolve_dtype(dtype), "device": torch.device(device)}
        self.dynamics = CartPoleDynamics(
            cart_mass=cart_mass,
            pole_mass=pole_mass,
            pole_length=pole_length,
            force_limit=force_limit,
            cart_friction=cart_friction,
            pole_friction=pole_friction,
            dt=dt,
            substeps=substeps,
            **kw,
        )
        self.horizon, self.temperature = int(horizon), float(temperature)
        self.noise_cov = control_noise_cov(noise_std, dt, 1, **kw)  # Σ_ε, (1, 1)
        # The force limit lives in the dynamics (saturation of ũ inside F), so the rollout
        # adds the noise to the command and does not clip it: TaskDefaults' clip_command is
        # False, and its saturate clips a command to the dynamics' torque_limit.
        self.weights = torch.tensor([position_weight, angle_weight, 0.0, velocity_weight], **kw)
        self.reward_steps, self.initial_spread = int(reward_steps), float(initial_spread)
        self.success_threshold, self.rail_limit = float(success_threshold), float(rail_limit)
        self._kw = kw

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Hanging down with a small uniform spread, shape (N, 4)."""
        x = (
            torch.rand(num_samples, 4, generator=generator, **self._kw) * 2 - 1
        ) * self.initial_spread
        x[:, 1] += math.pi
        return x

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """−(w_p p² + w_θ θ² + w_v θ̇²) on the last ``reward_steps`` states, (T+1, N, 4) → (T+1, N)."""
        reward = states.new_zeros(states.shape[:-1])
        rewarded = states[-self.reward_steps :]  # (K, N, 4)
        reward[-self.reward_steps :] = -(rewarded.square() * self.weights).sum(-1)
        return reward

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """``upright_error`` (rad), ``success_rate`` and ``cart_offset`` (m) of the rollouts."""
        rewarded = trajectories.states[-self.reward_steps :]  # (K, N, 4)
        angle_rms = wrap_angle(rewarded[..., 1]).square().mean(0).sqrt()  # (N,)
        position_rms = rewarded[..., 0].square().mean(0).sqrt()
        on_rail = (rewarded[..., 0].abs() <= self.rail_limit).all(0)
        success = (angle_rms < self.success_threshold) & on_rail
        return {
            "upright_error": float(angle_rms.mean()),
            "success_rate": float(success.to(angle_rms.dtype).mean()),
            "cart_offset": float(position_rms.mean()),
        }
