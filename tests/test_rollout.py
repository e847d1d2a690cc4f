"""Rollouts, path values and evaluation figures."""

from __future__ import annotations

import math

import torch

from pireps_torch.algorithms.values import path_values
from pireps_torch.evaluation import evaluate
from pireps_torch.gaussian import log_density
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import SwingUpTask


def _setup(**task_kw):
    task = SwingUpTask(num_links=2, horizon=12, reward_steps=5, **task_kw)
    policy = LinearGaussianPolicy(horizon=12, state_dim=4, action_dim=2, init_std=0.7)
    policy.gain.normal_(0, 0.3, generator=torch.Generator().manual_seed(0))
    return task, policy


def test_shapes_and_reproducibility():
    task, policy = _setup()
    a = rollout(task, policy, 50, generator=torch.Generator().manual_seed(1))
    b = rollout(task, policy, 50, generator=torch.Generator().manual_seed(1))
    assert a.states.shape == (13, 50, 4) and a.controls.shape == (12, 50, 2)
    assert a.rewards.shape == (13, 50) and a.log_ratio.shape == (12, 50)
    assert torch.equal(a.states, b.states) and torch.equal(a.log_ratio, b.log_ratio)
    assert torch.equal(a.controls, a.commands + a.noise)


def test_states_follow_the_dynamics_and_rewards_the_task():
    task, policy = _setup()
    traj = rollout(task, policy, 20, generator=torch.Generator().manual_seed(2))
    for t in range(task.horizon):
        assert torch.allclose(
            traj.states[t + 1], task.dynamics.step(t, traj.states[t], traj.controls[t])
        )
    q = traj.states[..., :2]
    expected = -1e4 * (q**2).sum(-1)
    expected[:-5] = 0
    assert torch.allclose(traj.rewards, expected)


def test_log_ratio_matches_independent_densities():
    task, policy = _setup()
    traj = rollout(task, policy, 30, generator=torch.Generator().manual_seed(3))
    var_noise = task.noise_std**2 / task.dynamics.dt
    for t in (0, 7):
        mean = policy.mean(t, traj.states[t])
        total = torch.distributions.MultivariateNormal(
            mean, policy.cov[t] + var_noise * torch.eye(2, dtype=torch.float64)
        )
        uc = torch.distributions.Normal(
            torch.tensor(0.0, dtype=torch.float64),
            torch.tensor(math.sqrt(var_noise), dtype=torch.float64),
        )
        ref = total.log_prob(traj.controls[t]) - uc.log_prob(traj.controls[t]).sum(-1)
        assert torch.allclose(traj.log_ratio[t], ref)


def test_deterministic_log_ratio_is_the_quadratic_control_cost_in_expectation():
    """For π̃ = N(μ, Σ_ε): E[log π̃ − log p_uc] = ½ μᵀ Σ_ε⁻¹ μ, per step."""
    task, policy = _setup()
    policy.offset.fill_(1.5)
    traj = rollout(
        task, policy, 4000, generator=torch.Generator().manual_seed(4), deterministic=True
    )
    assert torch.equal(traj.commands[0], policy.mean(0, traj.states[0]))
    var_noise = task.noise_std**2 / task.dynamics.dt
    cost = 0.5 * (traj.commands**2).sum(-1) / var_noise
    assert abs(float(traj.log_ratio.mean() - cost.mean())) < 0.02 * float(cost.mean())


def test_path_values_against_a_loop():
    task, policy = _setup()
    traj = rollout(task, policy, 10, generator=torch.Generator().manual_seed(5))
    lam = 2.0
    values = path_values(traj, lam)
    for t in range(task.horizon):
        ref = traj.rewards[t + 1 :].sum(0) / lam - traj.log_ratio[t:].sum(0)
        assert torch.allclose(values[t], ref)


def test_clip_command_saturates_before_the_noise():
    task, policy = _setup(clip_command=True)
    policy.offset.fill_(50.0)  # far beyond the 10 N·m limit
    traj = rollout(task, policy, 5, generator=torch.Generator().manual_seed(6), deterministic=True)
    applied = torch.clamp(traj.commands[0], -10, 10) + traj.noise[0]
    assert torch.allclose(traj.states[1], task.dynamics.step(0, traj.states[0], applied))


def test_evaluation_figures():
    task, policy = _setup()
    figures = evaluate(task, policy, 100, generator=torch.Generator().manual_seed(7))
    assert set(figures) >= {"return", "pi_objective", "balance_error", "success_rate"}
    assert 0.0 <= figures["success_rate"] <= 1.0
    # Hanging down, the balance error is about π.
    assert abs(figures["balance_error"] - math.pi / math.sqrt(2)) < 0.5


def test_without_control_noise_the_mean_policy_is_stepped_by_hand():
    task, policy = _setup(clip_command=True)
    policy.offset.copy_(
        20
        * torch.randn(
            policy.offset.shape,
            generator=torch.Generator().manual_seed(3),
            dtype=policy.offset.dtype,
        )
    )  # saturates, so the clip matters
    traj = rollout(
        task,
        policy,
        3,
        generator=torch.Generator().manual_seed(1),
        deterministic=True,
        control_noise=False,
    )
    assert torch.equal(traj.noise, torch.zeros_like(traj.noise))
    assert torch.equal(traj.controls, traj.commands)
    x = task.initial_state(3, torch.Generator().manual_seed(1))
    for t in range(task.horizon):
        u = torch.maximum(torch.minimum(policy.mean(t, x), task.torque_limit), -task.torque_limit)
        x = task.dynamics.step(t, x, u)
    assert torch.equal(traj.states[-1], x)


def test_the_steps_run_in_inference_mode_and_the_outputs_are_ordinary_tensors():
    """The per-step ops skip autograd's bookkeeping; what the rollout returns, and the
    policy's cached Cholesky factors, stay usable in autograd afterwards."""
    task, policy = _setup()
    seen = []
    step = task.dynamics.step

    def recording_step(t, x, u, generator=None):
        seen.append(torch.is_inference_mode_enabled())
        return step(t, x, u, generator)

    task.dynamics.step = recording_step
    traj = rollout(task, policy, 30, generator=torch.Generator().manual_seed(3))
    assert seen == [True] * task.horizon
    assert not torch.is_inference_mode_enabled()
    for name in ("states", "commands", "noise", "controls", "rewards", "log_ratio"):
        assert not getattr(traj, name).is_inference(), name
    assert not policy.exploration_tril().is_inference()
    # the fit's side of it: a log-density through the cached factors, differentiated
    mean = traj.commands.clone().requires_grad_()
    log_density(traj.controls - mean, policy.exploration_tril()).sum().backward()
    assert mean.grad is not None and torch.isfinite(mean.grad).all()


def test_an_mlp_policy_fits_what_its_rollout_sampled():
    """Its forward pass runs in the rollout's inference mode, its fit with autograd on the
    sampled states and controls."""
    from pireps_torch.policies import MLPPolicy

    task = SwingUpTask(num_links=2, horizon=6, reward_steps=3)
    policy = MLPPolicy(horizon=6, state_dim=4, action_dim=2, hidden_sizes=(8,), epochs=2)
    before = [p.detach().clone() for p in policy.parameters()]
    traj = rollout(task, policy, 40, generator=torch.Generator().manual_seed(4))
    weights = torch.full((6, 40), 1.0 / 40, dtype=torch.float64)
    policy.fit(traj.states[:-1], traj.controls, weights, task.noise_cov)
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.parameters(), strict=True))
