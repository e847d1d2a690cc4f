"""docs/algorithm.md §6 beyond the double integrator: on a coupled linear-Gaussian system with
4 states and 2 controls, step-based PI-REPS converges to the finite-horizon Riccati gains."""

from __future__ import annotations

import torch

from pireps_torch.algorithms import PIREPS
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks.linear_quadratic import LinearQuadraticTask

DT = 0.1


def _coupled_oscillators() -> LinearQuadraticTask:
    """Two damped masses on coupled springs (positions, velocities), each control acting on
    both masses, a state cost with cross terms: no block of A, B or Q is diagonal."""
    A = [
        [1.0, 0.0, DT, 0.0],
        [0.0, 1.0, 0.0, DT],
        [-0.5 * DT, 0.3 * DT, 1.0 - 0.1 * DT, 0.0],
        [0.3 * DT, -0.8 * DT, 0.0, 1.0 - 0.05 * DT],
    ]
    h = DT * DT
    B = [[0.5 * h, 0.1 * h], [-0.05 * h, 0.4 * h], [DT, 0.2 * DT], [-0.1 * DT, 0.8 * DT]]
    Q = [[20.0, 2.0, 0.0, 0.0], [2.0, 10.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.5], [0.0, 0.0, 0.5, 1.0]]
    return LinearQuadraticTask(
        A=A, B=B, state_cost=Q, horizon=20, dt=DT, noise_std=0.5,
        initial_mean=[1.0, -0.5, 0.0, 0.3], initial_std=0.2,
    )  # fmt: skip


def test_step_based_pireps_converges_to_the_riccati_gains_with_4_states_and_2_controls():
    task = _coupled_oscillators()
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
