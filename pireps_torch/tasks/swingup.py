"""The n-link swing-up tasks of the paper (docs/algorithm.md §5)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from pireps_torch.dynamics import NLinkPendulum
from pireps_torch.tasks.base import (
    TaskDefaults,
    check_initial_state_call,
    check_states,
    control_noise_cov,
    resolve_dtype,
)
from pireps_torch.validation import (
    check_choice,
    check_device,
    check_int_at_least,
    check_non_negative,
    check_positive,
    check_positive_int,
)

if TYPE_CHECKING:
    from pireps_torch.rollout import Trajectories

INERTIAS = ("rod", "toolbox")


class SwingUpTask(TaskDefaults):
    """Swing an n-link pendulum up from hanging down and balance it upright.

    Reward −(w_q qᵀq + w_q̇ q̇ᵀq̇) on the last ``reward_steps`` states (no angle wrapping);
    x_0 uniform with q_1 ∈ π ± a, q_{i>1} ∈ ±a, q̇ ∈ ±v. Evaluation: balance error is the
    mean over rollouts of the RMS of all joint angles over the rewarded states; success is
    the share of rollouts whose RMS is below ``success_threshold``.

    Args:
        num_links: n ≥ 1 (2: the paper's double link; every default is that task's).
        dt: control step (s).
        horizon: T control steps.
        torque_limit: |u_i| limit (N·m).
        friction: viscous joint friction (N·m·s).
        link_length, link_mass: per link (m, kg), centre of mass at mid-link.
        inertia: "rod" (m l²/12 about the centre of mass) or "toolbox" (m (l² + 10⁻⁴)/3,
            as the authors' MATLAB model).
        integrator, substeps: of the dynamics within one control step.
        noise_std: σ_w, Wiener-noise std per √s; Σ_ε = σ_w²/dt · I.
        temperature: λ.
        angle_weight, velocity_weight: w_q, w_q̇.
        reward_steps: how many final states are rewarded.
        initial_angle_spread, initial_velocity_spread: a, v above.
        success_threshold: RMS angle (rad) below which a rollout counts as balanced.
        clip_command: saturate u before adding the noise (toolbox) instead of saturating ũ.
        dtype, device: of every tensor of the task.
        compile: fuse the dynamics' substep loop with ``torch.compile`` (`NLinkPendulum`);
            the first rollout compiles for tens of seconds, so it pays only for large N or
            long runs (docs/performance.md).
    """

    def __init__(
        self,
        *,
        num_links: int = 2,
        dt: float = 0.066,
        horizon: int = 70,
        torque_limit: float = 10.0,
        friction: float = 0.025,
        link_length: float = 1.0,
        link_mass: float = 1.0,
        inertia: str = "rod",
        integrator: str = "semi_implicit_euler",
        substeps: int = 10,
        noise_std: float = math.sqrt(0.5),
        temperature: float = 1.0,
        angle_weight: float = 1e4,
        velocity_weight: float = 0.0,
        reward_steps: int = 20,
        initial_angle_spread: float = 0.05,
        initial_velocity_spread: float = 0.1,
        success_threshold: float = 0.15,
        clip_command: bool = False,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
        compile: bool = False,
    ) -> None:
        check_positive_int("num_links", num_links)
        check_positive("dt", dt)
        check_positive_int("horizon", horizon)
        check_positive("torque_limit", torque_limit)
        check_non_negative("friction", friction)
        check_positive("link_length", link_length)
        check_positive("link_mass", link_mass)
        check_choice("inertia", inertia, INERTIAS)
        check_positive_int("substeps", substeps)
        check_positive("noise_std", noise_std)
        check_positive("temperature", temperature)
        check_non_negative("angle_weight", angle_weight)
        check_non_negative("velocity_weight", velocity_weight)
        check_int_at_least("reward_steps", reward_steps, 1)
        if reward_steps > horizon + 1:
            raise ValueError(
                f"reward_steps must be <= horizon + 1 = {horizon + 1}, got {reward_steps}"
            )
        check_non_negative("initial_angle_spread", initial_angle_spread)
        check_non_negative("initial_velocity_spread", initial_velocity_spread)
        check_positive("success_threshold", success_threshold)
        kw = {"dtype": resolve_dtype(dtype), "device": check_device("device", device)}
        self.num_links, self.horizon, self.temperature = num_links, horizon, float(temperature)
        self.reward_steps, self.success_threshold = reward_steps, float(success_threshold)
        self.angle_weight, self.velocity_weight = float(angle_weight), float(velocity_weight)
        self.angle_spread, self.velocity_spread = (
            float(initial_angle_spread),
            float(initial_velocity_spread),
        )
        self.clip_command = bool(clip_command)
        if inertia == "rod":
            moment = link_mass * link_length**2 / 12.0
        else:
            moment = link_mass * (link_length**2 + 1e-4) / 3.0
        self.dynamics = NLinkPendulum(
            num_links=num_links,
            dt=dt,
            link_lengths=link_length,
            link_masses=link_mass,
            inertias=moment,
            friction=friction,
            torque_limit=None if clip_command else torque_limit,
            integrator=integrator,
            substeps=substeps,
            compile=bool(compile),
            **kw,
        )
        self.torque_limit = (
            torch.full((num_links,), float(torque_limit), **kw) if clip_command else None
        )
        self.noise_cov = control_noise_cov(noise_std, dt, num_links, **kw)
        self.noise_std = float(noise_std)
        self._kw = kw

    @property
    def state_dim(self) -> int:
        return 2 * self.num_links

    @property
    def action_dim(self) -> int:
        return self.num_links

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Hanging down with a small uniform spread, shape (N, 2n)."""
        num_samples = check_initial_state_call(self, num_samples, generator)
        n = self.num_links
        u = torch.rand(num_samples, 2 * n, generator=generator, **self._kw) * 2 - 1
        spread = torch.tensor([self.angle_spread] * n + [self.velocity_spread] * n, **self._kw)
        x = u * spread
        x[:, 0] += math.pi
        return x

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """−(w_q qᵀq + w_q̇ q̇ᵀq̇) on the last ``reward_steps`` states, (T+1, N, n) → (T+1, N)."""
        check_states(self, states)
        n, rewarded = self.num_links, states[-self.reward_steps :]
        # Only the rewarded steps are computed: the others are zeros, so no temporary spans T.
        cost = self.angle_weight * rewarded[..., :n].square().sum(-1)
        if self.velocity_weight:
            cost = cost.add_(rewarded[..., n:].square().sum(-1), alpha=self.velocity_weight)
        reward = states.new_zeros(states.shape[:-1])
        reward[-self.reward_steps :] = cost.neg_()
        return reward

    def balance_rms(self, states: torch.Tensor) -> torch.Tensor:
        """RMS of all joint angles over the rewarded states, (T+1, N, n) → (N,)."""
        q = states[-self.reward_steps :, :, : self.num_links]
        return (q**2).mean(dim=(0, 2)).sqrt()

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """Balance error (rad) and success rate of a batch of rollouts (docs/algorithm.md §5)."""
        check_states(self, getattr(trajectories, "states", None), "trajectories.states")
        rms = self.balance_rms(trajectories.states)
        return {
            "balance_error": float(rms.mean()),
            "success_rate": float((rms < self.success_threshold).to(rms.dtype).mean()),
        }
