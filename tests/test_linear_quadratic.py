"""The exact check of docs/algorithm.md §6: on a linear system PI-REPS converges to the Riccati gains."""

from __future__ import annotations

import torch

from pireps_torch.algorithms import PIREPS
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import double_integrator


def _relative_gain_error(gain, reference):
    return (gain - reference).flatten(1).norm(dim=1) / reference.flatten(1).norm(dim=1)


def test_riccati_against_a_brute_force_backward_pass():
    """The p* conditional from the Gaussian integral of exp(V/λ) p_uc, step by step."""
    task = double_integrator(horizon=4)
    gains, covs = task.riccati()
    A, B, Q = task.A, task.B, task.state_cost
    lam, noise = task.temperature, task.noise_cov
    P = Q.clone()  # V_T(x) = −½ xᵀQx
    for t in reversed(range(task.horizon)):
        # p*(ũ|x) ∝ N(ũ; 0, Σ_ε) exp(−½ (Ax + Bũ)ᵀ P (Ax + Bũ) / λ): precision and mean map
        precision = torch.linalg.inv(noise) + B.T @ P @ B / lam
        cov = torch.linalg.inv(precision)
        gain = -cov @ B.T @ P @ A / lam
        assert torch.allclose(gains[t], gain) and torch.allclose(covs[t], cov)
        # V_t(x) = r_t(x) + λ log ∫ …: quadratic with P_t = Q + AᵀPA − AᵀPB cov BᵀPA / λ
        P = Q + A.T @ P @ A - A.T @ P @ B @ cov @ B.T @ P @ A / lam


def test_step_based_pireps_converges_to_the_riccati_gains():
    task = double_integrator()  # dt 0.1, T 25
    optimal_gain, optimal_cov = task.riccati()
    assert (optimal_cov < task.noise_cov).all()  # p* is narrower than the noise (§6)
    policy = LinearGaussianPolicy(horizon=task.horizon, state_dim=2, action_dim=1, min_std=1e-3)
    algorithm = PIREPS(num_samples=2000, kl_bound=0.9)
    state = algorithm.init_state()
    generator = torch.Generator().manual_seed(0)
    gains = []
    for _ in range(60):
        traj = rollout(task, policy, 2000, generator=generator)
        state, _metrics = algorithm.update(task, policy, traj, state)
        gains.append(policy.gain.clone())
    averaged = torch.stack(gains[-30:]).mean(0)
    error = _relative_gain_error(averaged, optimal_gain)
    # Measured: 1.1% median (6% for a single iteration's gains); the spec's prototype 1.2%.
    assert error.median() < 0.03, error
    # The exploration covariance goes to its floor, as p*'s covariance is below Σ_ε.
    assert policy.exploration_std.max() < 0.05
    assert state.dual_fallbacks == 0
