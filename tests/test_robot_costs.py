"""RobotTask's costs: the velocity cost on the last ``velocity_steps`` states, the costs ×
``final_scale`` on the last ``final_steps``, and the energy cost, against formulas written out
per step and MuJoCo's own energy."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

pytest.importorskip("mujoco")

from pireps_torch.tasks.robot import RobotTask
from pireps_torch.validation import ConfigError

MODEL = str(Path(__file__).parents[1] / "pireps_torch" / "models" / "double_link.xml")
HORIZON = 9


def _task(**kw) -> RobotTask:
    base = {
        "model": MODEL,
        "frame_skip": 2,
        "horizon": HORIZON,
        "nthread": 1,
        "joint_targets": {"joint0": 0.5, "joint1": -0.25},
        "joint_weight": 3.0,
        "velocity_weight": 0.5,
        "reward_steps": 6,
    }
    return RobotTask(**(base | kw))


def _states() -> torch.Tensor:
    gen = torch.Generator().manual_seed(3)
    return torch.randn(HORIZON + 1, 4, 4, generator=gen, dtype=torch.float64)


def _by_hand(states, *, reward_steps, velocity_steps, final_steps, final_scale):
    """r_t = −s_t (w_q Σ_j (q_j − q*_j)² + v_t w_v q̇ᵀq̇) on the window, one step at a time."""
    rows = []
    for t in range(HORIZON + 1):
        x = states[t]
        left = HORIZON + 1 - t  # states from t to the end
        joint = (x[:, 0] - 0.5) ** 2 + (x[:, 1] + 0.25) ** 2
        speed = x[:, 2] ** 2 + x[:, 3] ** 2
        cost = 3.0 * joint + (0.5 * speed if left <= velocity_steps else 0.0)
        cost = cost * (final_scale if left <= final_steps else 1.0)
        rows.append(-cost if left <= reward_steps else torch.zeros_like(cost))
    return torch.stack(rows)


@pytest.mark.parametrize(
    ("velocity_steps", "final_steps", "final_scale"),
    [(None, 0, 1.0), (2, 0, 1.0), (None, 3, 10.0), (1, 6, 0.25), (6, 1, 4.0)],
)
def test_the_windows_weight_each_step_as_the_formula(velocity_steps, final_steps, final_scale):
    task = _task(velocity_steps=velocity_steps, final_steps=final_steps, final_scale=final_scale)
    states = _states()
    expected = _by_hand(
        states,
        reward_steps=6,
        velocity_steps=6 if velocity_steps is None else velocity_steps,
        final_steps=final_steps,
        final_scale=final_scale,
    )
    torch.testing.assert_close(task.reward(states), expected, rtol=1e-14, atol=0)


def test_the_default_windows_leave_the_reward_unchanged_bit_for_bit():
    states = _states()
    plain = _task().reward(states)
    same = _task(velocity_steps=6, final_steps=6, final_scale=1.0).reward(states)
    assert torch.equal(plain, same)
    window = states[-6:]
    written = -(
        0.5 * window[..., 2:].square().sum(-1)
        + 3.0 * ((window[..., 0] - 0.5).square() + (window[..., 1] + 0.25).square())
    )
    assert torch.equal(plain[-6:], written) and bool((plain[:-6] == 0).all())


def test_the_windows_are_kept_in_the_constructor_arguments():
    task = _task(velocity_steps=2, final_steps=3, final_scale=5.0)
    args = task.constructor_arguments()
    assert (args["velocity_steps"], args["final_steps"], args["final_scale"]) == (2, 3, 5.0)
    assert torch.equal(RobotTask(**args).reward(_states()), task.reward(_states()))


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"velocity_steps": 7}, "velocity_steps must be <= reward_steps = 6, got 7"),
        ({"velocity_steps": 0}, "velocity_steps"),
        ({"final_steps": 7}, "final_steps must be <= reward_steps = 6, got 7"),
        ({"final_steps": -1}, "final_steps"),
        ({"final_scale": 0.0}, "final_scale"),
        ({"final_scale": float("nan")}, "final_scale"),
    ],
)
def test_bad_windows_are_refused_with_the_value(kw, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        _task(**kw)


def _mj_energy(task, states: torch.Tensor) -> torch.Tensor:
    """data.energy of each state by mj_forward on the task's own model, one at a time."""
    import mujoco

    m = task.dynamics.model
    data = mujoco.MjData(m)
    out = []
    for x in states.reshape(-1, states.shape[-1]).numpy():
        data.qpos[:], data.qvel[:] = x[: m.nq], x[m.nq : m.nq + m.nv]
        mujoco.mj_forward(m, data)
        mujoco.mj_energyPos(m, data)
        mujoco.mj_energyVel(m, data)
        out.append(float(data.energy.sum()))
    return torch.tensor(out, dtype=torch.float64).reshape(states.shape[:-1])


def test_the_energy_cost_is_mujocos_energy_of_each_state_and_of_the_target_pose():
    only = {"joint_targets": None, "joint_weight": 0.0, "velocity_weight": 0.0}
    task = _task(**only, energy_target={"joint0": 0.0, "joint1": 0.0}, energy_weight=2.0)
    upright = torch.zeros(1, 4, dtype=torch.float64)
    assert task.energy_target == pytest.approx(float(_mj_energy(task, upright)[0]), abs=1e-12)
    # moving states in one batch: each gets its own kinetic energy (not its neighbour's)
    states = _states() * torch.tensor([3.0, 3.0, 4.0, 4.0], dtype=torch.float64)
    energy = _mj_energy(task, states)
    assert float(energy.std()) > 1.0
    expected = torch.zeros_like(energy)
    expected[-6:] = -2.0 * (energy[-6:] - task.energy_target).square()
    torch.testing.assert_close(task.reward(states), expected, rtol=1e-12, atol=1e-9)
    number = _task(**only, energy_target=task.energy_target, energy_weight=2.0)
    torch.testing.assert_close(number.reward(states), task.reward(states), rtol=0, atol=0)


def test_an_energy_target_alone_is_scored_by_its_rms_error():
    task = _task(joint_targets=None, energy_target=0.0, energy_weight=1.0, success_threshold=1e9)
    states = _states()
    figures = task.metrics(SimpleNamespace(states=states))  # metrics reads only the states
    rms = _mj_energy(task, states[-6:]).square().mean(0).sqrt()
    assert figures["target_error"] == pytest.approx(float(rms.mean()), rel=1e-12)
    assert figures["success_rate"] == 1.0


def test_a_bad_energy_target_is_refused():
    with pytest.raises(ConfigError, match=r"energy_target: .* has no joint 'elbow'"):
        _task(energy_target={"elbow": 0.0}, energy_weight=1.0)
    with pytest.raises(ConfigError, match="energy_target must be a finite number"):
        _task(energy_target=float("inf"), energy_weight=1.0)
    with pytest.raises(ConfigError, match="energy_weight"):
        _task(energy_target=0.0, energy_weight=-1.0)
