"""iLQR on a task's own model (pireps_torch/algorithms/ilqr.py): exact on a linear-quadratic
task, autograd derivatives against finite differences, the policy it initialises, bad input."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import COUPLED_DT, coupled_oscillators

from pireps_torch.algorithms.ilqr import (
    ILQR,
    NotDifferentiableError,
    control_cost_matrix,
    ilqr_policy,
    linearise_dynamics,
    quadratise_reward,
    step_rewards,
    uncompiled,
)
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.tasks import SwingUpTask


def test_one_iteration_on_a_linear_quadratic_task_is_the_riccati_solution():
    task = coupled_oscillators()
    gain, _ = task.riccati()
    solution = ILQR(iterations=1).solve(task)
    assert torch.allclose(solution.gain, gain, rtol=1e-9, atol=1e-9)
    # the law is K_t x exactly: no offset once the nominal is the LQR trajectory
    assert solution.offset.abs().max() < 1e-9
    # and a second iteration cannot improve on it
    again = ILQR(iterations=5).solve(task)
    assert again.converged and again.iterations == 2
    assert math.isclose(again.costs[-1], solution.costs[-1], rel_tol=1e-12)


def test_the_nominal_cost_is_the_lqr_value_of_the_mean_initial_state():
    task = coupled_oscillators()
    solution = ILQR(iterations=1).solve(task)
    x0 = solution.states[0]
    # V_0(x_0) = ½ x_0ᵀ P_0 x_0 with P from the Riccati recursion (state cost at t = 1 … T)
    r = control_cost_matrix(task)
    a, b, q = task.A, task.B, task.state_cost
    p = q.clone()
    for _ in range(task.horizon - 1):
        k = -torch.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a + b @ k)
    k = -torch.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    p0 = a.T @ p @ (a + b @ k)  # no state cost at t = 0
    assert math.isclose(solution.costs[-1], float(0.5 * x0 @ p0 @ x0), rel_tol=1e-9)


def test_control_cost_is_temperature_over_noise_covariance():
    task = coupled_oscillators(temperature=2.5)
    expected = 2.5 * torch.linalg.inv(task.noise_cov)
    assert torch.allclose(control_cost_matrix(task), expected)


@pytest.mark.parametrize("links", [2, 4])
def test_jacobians_agree_with_finite_differences(links):
    task = SwingUpTask(num_links=links, torque_limit=50.0)
    gen = torch.Generator().manual_seed(links)
    n, m = task.state_dim, task.action_dim
    x = torch.randn(3, n, generator=gen, dtype=torch.float64)
    u = 3.0 * torch.randn(3, m, generator=gen, dtype=torch.float64)
    a, b = linearise_dynamics(task.dynamics, x, u)
    assert a.shape == (3, n, n) and b.shape == (3, n, m)
    eps = 1e-6
    step = task.dynamics.step
    for j in range(n):
        e = torch.zeros(n, dtype=torch.float64)
        e[j] = eps
        fd = (step(0, x + e, u) - step(0, x - e, u)) / (2 * eps)
        assert torch.allclose(a[:, :, j], fd, rtol=1e-5, atol=1e-6)
    for j in range(m):
        e = torch.zeros(m, dtype=torch.float64)
        e[j] = eps
        fd = (step(0, x, u + e) - step(0, x, u - e)) / (2 * eps)
        assert torch.allclose(b[:, :, j], fd, rtol=1e-5, atol=1e-6)


def test_saturated_controls_have_no_influence_in_the_jacobian():
    task = SwingUpTask(num_links=2, torque_limit=1.0)
    x = torch.zeros(1, 4, dtype=torch.float64)
    u = torch.tensor([[5.0, 0.5]], dtype=torch.float64)
    _, b = linearise_dynamics(task.dynamics, x, u)
    assert b[0, :, 0].abs().max() == 0 and b[0, :, 1].abs().max() > 0


def test_reward_quadratisation_of_the_swing_up_is_exact():
    task = SwingUpTask(num_links=2)
    states = torch.randn(task.horizon + 1, 4, dtype=torch.float64)
    grad, hess = quadratise_reward(task, states)
    rewarded = torch.zeros(task.horizon + 1, dtype=torch.float64)
    rewarded[-task.reward_steps :] = 1.0
    expected = -2 * task.angle_weight * states * rewarded[:, None]
    expected[:, 2:] = 0.0
    assert torch.allclose(grad, expected)
    diag = torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    expected_h = -2 * task.angle_weight * rewarded[:, None, None] * torch.diag(diag)
    assert torch.allclose(hess, expected_h)


def test_box_constraints_keep_the_controls_inside_the_limit():
    task = SwingUpTask(num_links=2, torque_limit=2.0, horizon=20, reward_steps=5)
    solution = ILQR(iterations=15).solve(task)
    assert solution.controls.abs().max() <= 2.0 + 1e-12
    assert solution.costs[-1] < solution.costs[0]
    assert all(b <= a for a, b in zip(solution.costs, solution.costs[1:], strict=False))


def test_ilqr_policy_initialises_a_linear_gaussian_policy_with_the_law():
    task = coupled_oscillators()
    solver = ILQR(iterations=1)
    policy = ilqr_policy(
        task=task, solver=solver, horizon=20, state_dim=4, action_dim=2, init_std=0.3
    )
    assert isinstance(policy, LinearGaussianPolicy)
    gain, _ = task.riccati()
    assert torch.allclose(policy.gain, gain, rtol=1e-9, atol=1e-9)
    assert torch.allclose(policy.exploration_std, torch.full((20, 2), 0.3, dtype=torch.float64))
    # the policy's mean is the law: u = k_t + K_t x
    x = torch.randn(5, 4, dtype=torch.float64)
    assert torch.allclose(policy.mean(3, x), x @ gain[3].T, atol=1e-9)
    with pytest.raises(ValueError, match="horizon=7 does not fit the task"):
        ilqr_policy(task=task, solver=solver, horizon=7, state_dim=4, action_dim=2)
    open_loop = ilqr_policy(
        task=task, solver=solver, horizon=20, state_dim=4, action_dim=2, feedback=False
    )
    assert open_loop.gain.abs().max() == 0


def test_uncompiled_copy_of_a_compiled_task():
    task = SwingUpTask(num_links=2, compile=True, torque_limit=7.0)
    copy = uncompiled(task)
    assert copy is not task and not copy.dynamics.compile
    assert torch.equal(copy.dynamics.torque_limit, task.dynamics.torque_limit)
    plain = SwingUpTask(num_links=2)
    assert uncompiled(plain) is plain


class _NumpyDynamics:
    """A step computed outside torch's autograd (as a MuJoCo simulation is)."""

    state_dim, action_dim, dt, torque_limit = 4, 2, COUPLED_DT, None

    def __init__(self, inner):
        self.inner = inner

    def step(self, t, x, u, generator=None):
        with torch.no_grad():
            return self.inner.step(t, x, u)


def test_a_task_without_differentiable_dynamics_gets_a_clear_error():
    task = coupled_oscillators()
    task.dynamics = _NumpyDynamics(task.dynamics)
    with pytest.raises(NotDifferentiableError, match="cannot be linearised"):
        ILQR(iterations=1).solve(task)


def test_bad_shapes_are_refused():
    task = coupled_oscillators()
    x, u = torch.zeros(3, 4, dtype=torch.float64), torch.zeros(3, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"states must have shape \(T, n=4\)"):
        linearise_dynamics(task.dynamics, x[:, :3], u)
    with pytest.raises(ValueError, match=r"controls must have shape \(T=3, m=2\)"):
        linearise_dynamics(task.dynamics, x, u[:2])
    with pytest.raises(ValueError, match=r"states must have shape \(T\+1=21, n=4\)"):
        quadratise_reward(task, x)
    with pytest.raises(ValueError, match=r"initial_state must be a tensor of shape \(n=4,\)"):
        ILQR(iterations=1).solve(task, initial_state=torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"initial_controls must be a tensor of shape \(T=20"):
        ILQR(iterations=1).solve(task, initial_controls=torch.zeros(20, 3))
    with pytest.raises(ValueError, match="must be finite"):
        ILQR(iterations=1).solve(task, initial_controls=torch.full((20, 2), math.nan))
    with pytest.raises(ValueError, match="iterations"):
        ILQR(iterations=0)


def test_policy_initialise_checks_its_input():
    policy = LinearGaussianPolicy(horizon=3, state_dim=2, action_dim=1)
    with pytest.raises(ValueError, match=r"offset must be a tensor of shape \(3, 1\)"):
        policy.initialise(offset=torch.zeros(3, 2), gain=torch.zeros(3, 1, 2))
    with pytest.raises(ValueError, match="gain must be finite"):
        policy.initialise(offset=torch.zeros(3, 1), gain=torch.full((3, 1, 2), math.inf))
    open_loop = LinearGaussianPolicy(horizon=3, state_dim=2, action_dim=1, feedback=False)
    with pytest.raises(ValueError, match="feedback=False"):
        open_loop.initialise(offset=torch.zeros(3, 1), gain=torch.ones(3, 1, 2))


def test_step_rewards_with_a_lead_are_the_task_rewards_of_later_steps():
    task = SwingUpTask(num_links=2, horizon=10, reward_steps=3)
    states = torch.randn(2, 11, 4, dtype=torch.float64)
    own = task.reward(states.transpose(0, 1)).T
    assert torch.equal(step_rewards(task, states), own)
    led = step_rewards(task, states, lead=2)
    weight = torch.zeros(11, dtype=torch.float64)
    weight[6:] = 1.0  # steps 8, 9, 10 rewarded → x_6 … x_10 score at steps ≥ 8
    expected = -task.angle_weight * states[..., :2].square().sum(-1) * weight
    assert torch.allclose(led, expected)


def test_the_policy_config_builds_the_ilqr_initialised_policy():
    from helpers import compose_config

    from pireps_torch.cli import build

    cfg = compose_config(
        "task=linear_quadratic", "policy=linear_gaussian_ilqr", "policy.solver.iterations=1"
    )
    built = build(cfg)
    gain, _ = built["task"].riccati()
    assert type(built["policy"]) is LinearGaussianPolicy
    assert torch.allclose(built["policy"].gain, gain, rtol=1e-9, atol=1e-9)
    experiment = compose_config("+experiment=quad_link_ilqr", "seed=2")
    assert experiment.task.num_links == 4 and experiment.task.compile
    assert experiment.policy._target_ == "pireps_torch.algorithms.ilqr.ilqr_policy"
    assert experiment.algorithm._target_ == "pireps_torch.algorithms.ScheduledPIREPS"
    assert experiment.algorithm.num_samples_final == 3600
