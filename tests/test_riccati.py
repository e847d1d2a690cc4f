"""docs/algorithm.md §6 beyond the double integrator: on a coupled linear-Gaussian system with
4 states and 2 controls, step-based PI-REPS converges to the finite-horizon Riccati gains."""

from __future__ import annotations

import torch
from helpers import coupled_oscillators

from pireps_torch.algorithms import PIREPS
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout


def test_step_based_pireps_converges_to_the_riccati_gains_with_4_states_and_2_controls():
    task = coupled_oscillators()
    optimal_gain, optimal_cov = task.riccati()
    assert optimal_gain.shape == (20, 2, 4)
    # p*'s total-control covariance is below Σ_ε (in the matrix sense, §6)
    assert (torch.linalg.eigvalsh(task.noise_cov - optimal_cov) > 0).all()
    policy = LinearGaussianPolicy(horizon=20, state_dim=4, action_dim=2, min_std=1e-3)
    algorithm = PIREPS(num_samples=2000, kl_bound=0.9)
    state = algorithm.init_state()
    generator = torch.Generator().manual_seed(0)
    gains = []
    for _ in range(60):
        trajectories = rollout(task, policy, 2000, generator=generator)
        state, _ = algorithm.update(task, policy, trajectories, state)
        gains.append(policy.gain.clone())
    averaged = torch.stack(gains[-30:]).mean(0)
    error = (averaged - optimal_gain).flatten(1).norm(dim=1) / optimal_gain.flatten(1).norm(dim=1)
    # Measured: 2.0% median over the 20 steps (10% for the last iteration's gains alone).
    assert error.median() < 0.03, error
    assert policy.exploration_std.max() < 0.05  # at its floor, as p* is narrower than Σ_ε
    assert state.dual_fallbacks == 0
