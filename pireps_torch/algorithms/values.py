"""Path values to come (docs/algorithm.md §2 step 2)."""

from __future__ import annotations

import torch

from pireps_torch.rollout import Trajectories


def reverse_cumsum(x: torch.Tensor) -> torch.Tensor:
    """y_t = Σ_{h ≥ t} x_h along dim 0."""
    return x.flip(0).cumsum(0).flip(0)


def path_values(trajectories: Trajectories, temperature: float) -> torch.Tensor:
    """A_t^i = Σ_{h>t} r(x_h^i)/λ − Σ_{h≥t} [log π̃_h(ũ_h^i|x_h^i) − log p_uc(ũ_h^i)].

    This is S/λ − log q of the paper, from step t on. Returned in float64, shape (T, N).
    """
    rewards = trajectories.rewards.to(torch.float64)
    log_ratio = trajectories.log_ratio.to(torch.float64)
    return reverse_cumsum(rewards[1:]) / temperature - reverse_cumsum(log_ratio)
