"""The torch-native stand-in of a MuJoCo task (tasks/torch_native.py) and the RK4 integrator of
`RigidBodyDynamics`: on dm_control's acrobot the RK4 step is MuJoCo's to ~1e-14, the
stand-in's reward is `RobotTask.reward` and its points are MuJoCo's, it has autograd
derivatives (iLQR can use it), and what it cannot model is refused."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("mujoco")
pytest.importorskip("dm_control")

from helpers import compose_config, energy_acrobot

from pireps_torch.algorithms.ilqr import ILQR, linearise_dynamics, quadratise_reward
from pireps_torch.cli import build
from pireps_torch.dynamics.mujoco import MujocoKinematics, resolve_model_path
from pireps_torch.dynamics.rigid_body import RigidBodyDynamics
from pireps_torch.tasks.torch_native import TorchNativeRobotTask
from pireps_torch.validation import ConfigError

ACROBOT = "pkg://dm_control/suite/acrobot.xml"


@pytest.fixture(scope="module")
def task():
    return build(compose_config("task=acrobot", "task.nthread=1"))["task"]


@pytest.fixture(scope="module")
def stand_in(task):
    return TorchNativeRobotTask(task=task)


def _states(num: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    q = torch.rand(num, 2, generator=gen, dtype=torch.float64) * 8 - 4
    qd = torch.randn(num, 2, generator=gen, dtype=torch.float64) * 4
    return torch.cat((q, qd), -1)


def test_rk4_steps_as_mujoco_rk4(task, stand_in):
    assert stand_in.integrator == "rk4" and stand_in.dynamics.substeps == 10
    x = _states(64)
    gen = torch.Generator().manual_seed(1)
    xm, xt = x, x
    for t in range(10):
        u = torch.randn(64, 1, generator=gen, dtype=torch.float64) * 1.5  # beyond ±1: clipped
        xm, xt = task.dynamics.step(t, xm, u), stand_in.dynamics.step(t, xt, u)
        if t == 0:
            assert (xm - xt).abs().max() < 1e-12
    assert (xm - xt).abs().max() < 1e-9  # 1 s of a chaotic system


def test_rk4_is_fourth_order_on_its_own():
    path = resolve_model_path(ACROBOT)
    x, u = _states(8, seed=2), torch.full((8, 1), 0.3, dtype=torch.float64)
    fine = RigidBodyDynamics(path=path, dt=0.1, substeps=400, integrator="rk4").step(0, x, u)
    errors = [
        (RigidBodyDynamics(path=path, dt=0.1, substeps=s, integrator="rk4").step(0, x, u) - fine)
        .abs()
        .max()
        for s in (10, 20)
    ]
    assert 12 < float(errors[0] / errors[1]) < 20  # halving h: error / 2⁴


def test_integrator_is_checked_and_described():
    path = resolve_model_path(ACROBOT)
    with pytest.raises(ConfigError, match="integrator must be one of"):
        RigidBodyDynamics(path=path, dt=0.1, integrator="rk2")
    dynamics = RigidBodyDynamics(path=path, dt=0.1, integrator="rk4")
    assert dynamics.constructor_arguments()["integrator"] == "rk4"
    again = RigidBodyDynamics(**dynamics.constructor_arguments())
    assert again.integrator == "rk4"


def test_reward_and_points_are_the_tasks(task, stand_in):
    states = _states(300).reshape(3, 100, 4)  # (T+1 = 3 steps, N = 100): any layout
    points = MujocoKinematics(task.dynamics, ["tip", "target"])(states)
    assert torch.allclose(stand_in.points(states), points, rtol=0, atol=1e-12)
    trajectory = _states(101 * 7, seed=3).reshape(101, 7, 4)
    reward = stand_in.reward(trajectory)
    assert torch.allclose(reward, task.reward(trajectory), rtol=1e-13, atol=1e-10)
    assert stand_in.horizon == task.horizon and torch.equal(stand_in.noise_cov, task.noise_cov)


def test_the_stand_in_differentiates(stand_in):
    x = _states(5, seed=4)
    u = torch.full((5, 1), 0.2, dtype=torch.float64)
    a, b = linearise_dynamics(stand_in.dynamics, x, u)
    h = 1e-6
    for i in range(4):
        dx = torch.zeros(4, dtype=torch.float64)
        dx[i] = h
        column = (stand_in.dynamics.step(0, x + dx, u) - stand_in.dynamics.step(0, x - dx, u)) / (
            2 * h
        )
        assert torch.allclose(a[:, :, i], column, rtol=1e-5, atol=1e-6)
    column = (stand_in.dynamics.step(0, x, u + h) - stand_in.dynamics.step(0, x, u - h)) / (2 * h)
    assert torch.allclose(b[:, :, 0], column, rtol=1e-5, atol=1e-6)
    grad, hess = quadratise_reward(stand_in, _states(101, seed=5))
    assert torch.isfinite(grad).all() and torch.isfinite(hess).all()
    assert grad.abs().sum() > 0


def test_ilqr_runs_on_the_stand_in_and_keeps_the_box(task, stand_in):
    short = ("task.horizon=8", "task.reward_steps=9", "task.success_steps=5")
    short = build(compose_config("task=acrobot", "task.nthread=1", *short))["task"]
    solution = ILQR(iterations=3).solve(TorchNativeRobotTask(task=short))
    assert solution.controls.abs().max() <= 1.0 + 1e-12
    assert solution.costs[-1] <= solution.costs[0]


def test_what_it_cannot_model_is_refused(task):
    with pytest.raises(ConfigError, match="must be a RobotTask"):
        TorchNativeRobotTask(task=object())
    energy = energy_acrobot()
    with pytest.raises(ConfigError, match="energy"):
        TorchNativeRobotTask(task=energy)
