"""A task with two equally good solutions: pass a round obstacle on the left or on the right.

A point mass in the plane (a 2-D double integrator, x = (p_x, p_y, v_x, v_y), ũ = force)
starts at rest at the origin and must reach a goal straight ahead at rest; a disk sits on the
straight line between them. The task is mirror symmetric in p_x, so the optimal path
distribution p* is bimodal: half its mass goes left of the obstacle and half right.

With linear dynamics, a linear-Gaussian policy makes the path distribution exactly Gaussian,
so its weighted ML fit (a moment projection of the bimodal target) can only average the two
modes or drop one; a mixture policy can keep both. `tools/mixture_demo.py` shows it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from pireps_torch.dynamics import LinearGaussianDynamics
from pireps_torch.tasks.base import (
    TaskDefaults,
    check_initial_state_call,
    check_states,
    control_noise_cov,
    resolve_dtype,
)
from pireps_torch.validation import (
    check_device,
    check_int_at_least,
    check_non_negative,
    check_positive,
    check_positive_int,
)

if TYPE_CHECKING:
    from pireps_torch.rollout import Trajectories


class ObstacleTask(TaskDefaults):
    """Reach (0, goal_distance) at rest from rest at the origin around a disk of radius r.

    Reward r_t(x) = −w_o·max(0, 1 − d_t²/r²)·[t ≥ 1] − (w_g |p_t − g|² + w_v |v_t|²)·[t in
    the last ``goal_steps``], with d_t the distance to the obstacle's centre
    (0, obstacle_position). No torque limit.

    Evaluation: ``success_rate`` (never inside the disk and within ``goal_tolerance`` of the
    goal at T), ``collision_rate``, ``left_share`` / ``right_share`` (of the collision-free
    rollouts, the side of the obstacle they pass: the sign of p_x where p_y is nearest the
    obstacle's centre) and ``final_distance`` (mean |p_T − g|).

    Args:
        dt: control step (s). horizon: T.
        goal_distance: g_y (m). obstacle_position: the centre's y (m). obstacle_radius: r (m).
        goal_weight, velocity_weight, obstacle_weight: w_g, w_v, w_o.
        goal_steps: how many final states carry the goal reward.
        goal_tolerance: the success radius around the goal (m).
        noise_std: σ_w; Σ_ε = σ_w²/dt · I.
        temperature: λ.
        initial_spread: x_0 uniform in ± this on every coordinate.
        dtype, device: of every tensor of the task.
    """

    def __init__(
        self,
        *,
        dt: float = 0.1,
        horizon: int = 30,
        goal_distance: float = 2.0,
        obstacle_position: float = 1.0,
        obstacle_radius: float = 0.5,
        goal_weight: float = 200.0,
        velocity_weight: float = 20.0,
        obstacle_weight: float = 200.0,
        goal_steps: int = 5,
        goal_tolerance: float = 0.2,
        noise_std: float = 0.1,
        temperature: float = 1.0,
        initial_spread: float = 0.01,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        check_positive("dt", dt)
        check_positive_int("horizon", horizon)
        for name, value in (
            ("goal_distance", goal_distance),
            ("obstacle_radius", obstacle_radius),
            ("goal_tolerance", goal_tolerance),
            ("noise_std", noise_std),
            ("temperature", temperature),
        ):
            check_positive(name, value)
        for name, value in (
            ("goal_weight", goal_weight),
            ("velocity_weight", velocity_weight),
            ("obstacle_weight", obstacle_weight),
            ("initial_spread", initial_spread),
            ("obstacle_position", obstacle_position),
        ):
            check_non_negative(name, value)
        check_int_at_least("goal_steps", goal_steps, 1)
        if goal_steps > horizon + 1:
            raise ValueError(f"goal_steps must be <= horizon + 1 = {horizon + 1}, got {goal_steps}")
        kw = {"dtype": resolve_dtype(dtype), "device": check_device("device", device)}
        eye, zero = torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64)
        A = torch.cat([torch.cat([eye, dt * eye], 1), torch.cat([zero, eye], 1)], 0)
        B = torch.cat([0.5 * dt * dt * eye, dt * eye], 0)
        self.dynamics = LinearGaussianDynamics(A=A, B=B, dt=dt, **kw)
        self.horizon, self.temperature = horizon, float(temperature)
        self.noise_cov = control_noise_cov(noise_std, dt, 2, **kw)
        self.clip_command, self.torque_limit = False, None
        self.goal = torch.tensor([0.0, goal_distance], **kw)
        self.obstacle = torch.tensor([0.0, obstacle_position], **kw)
        self.obstacle_radius, self.goal_tolerance = float(obstacle_radius), float(goal_tolerance)
        self.goal_weight, self.velocity_weight = float(goal_weight), float(velocity_weight)
        self.obstacle_weight, self.goal_steps = float(obstacle_weight), goal_steps
        self.initial_spread = float(initial_spread)
        self._kw = kw

    @property
    def state_dim(self) -> int:
        return 4

    @property
    def action_dim(self) -> int:
        return 2

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """At rest at the origin with a small uniform spread, shape (N, 4)."""
        num_samples = check_initial_state_call(self, num_samples, generator)
        u = torch.rand(num_samples, 4, generator=generator, **self._kw) * 2 - 1
        return u * self.initial_spread

    def _obstacle_distance_sq(self, states: torch.Tensor) -> torch.Tensor:
        return ((states[..., :2] - self.obstacle) ** 2).sum(-1)

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """Obstacle penalty on x_1 … x_T, goal terms on the last ``goal_steps``; (T+1, N, 4) → (T+1, N)."""
        check_states(self, states)
        depth = (1.0 - self._obstacle_distance_sq(states) / self.obstacle_radius**2).clamp_min(0.0)
        cost = self.obstacle_weight * depth
        cost[0] = 0.0
        goal = self.goal_weight * ((states[..., :2] - self.goal) ** 2).sum(-1)
        goal = goal + self.velocity_weight * (states[..., 2:] ** 2).sum(-1)
        steps = torch.arange(states.shape[0], device=states.device)
        rewarded = (steps >= states.shape[0] - self.goal_steps)[:, None]
        return -(cost + torch.where(rewarded, goal, torch.zeros_like(goal)))

    def sides(self, states: torch.Tensor) -> torch.Tensor:
        """−1 (left) or +1 (right): the sign of p_x where p_y is nearest the obstacle, (T+1, N, 4) → (N,)."""
        nearest = (states[..., 1] - self.obstacle[1]).abs().argmin(dim=0)  # (N,)
        px = states[..., 0].gather(0, nearest[None])[0]
        return torch.where(px < 0, -1.0, 1.0).to(states.dtype)

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """Success, collision rate, the share passing left / right, final distance to the goal."""
        check_states(self, getattr(trajectories, "states", None), "trajectories.states")
        states = trajectories.states
        collided = (self._obstacle_distance_sq(states) < self.obstacle_radius**2).any(dim=0)
        final = ((states[-1, :, :2] - self.goal) ** 2).sum(-1).sqrt()
        success = ~collided & (final < self.goal_tolerance)
        side = self.sides(states)
        free = (~collided).to(states.dtype)
        passed = free.sum().clamp_min(1.0)
        return {
            "success_rate": float(success.to(states.dtype).mean()),
            "collision_rate": float(collided.to(states.dtype).mean()),
            "left_share": float(((side < 0) * free).sum() / passed),
            "right_share": float(((side > 0) * free).sum() / passed),
            "final_distance": float(final.mean()),
        }
