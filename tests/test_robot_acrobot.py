"""The acrobot task (task=acrobot, dm_control's model): the target is upright in the model's
angle convention, the tip cost needs no angle wrapping, and the noise is what the config says."""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("mujoco")
pytest.importorskip("dm_control")

from helpers import compose_config, energy_acrobot

from pireps_torch.cli import build


@pytest.fixture(scope="module")
def task():
    return build(compose_config("task=acrobot", "task.nthread=1"))["task"]


def _state(shoulder: float, elbow: float) -> torch.Tensor:
    return torch.tensor([shoulder, elbow, 0.0, 0.0], dtype=torch.float64)


def test_the_target_is_upright_and_the_tip_cost_wraps_around_full_turns(task):
    two_pi = 2 * math.pi
    states = torch.stack(
        [
            _state(0.0, 0.0),  # upright: qpos = 0 points both capsules along +z
            _state(two_pi, 0.0),  # the same pose after a full turn of the shoulder
            _state(-two_pi, two_pi),  # ... and of both joints
            _state(math.pi, 0.0),  # hanging: the tip at z = 0, 4 m below the target
            _state(math.pi, math.pi),  # upper arm down, lower arm folded up: tip at z = 2
            _state(math.pi / 2, 0.0),  # horizontal: tip at (2, 0, 2)
        ]
    )
    squared = task.errors(states)["position"]
    expected = torch.tensor([0.0, 0.0, 0.0, 16.0, 4.0, 8.0], dtype=torch.float64)
    torch.testing.assert_close(squared, expected, atol=1e-12, rtol=0)


def test_the_reward_is_the_tip_and_velocity_cost_on_every_state(task):
    x = torch.stack([_state(math.pi, 0.0), _state(0.0, 0.0)])
    x[1, 2:] = torch.tensor([1.0, -2.0], dtype=torch.float64)
    states = x.expand(task.horizon + 1, 2, 4)
    reward = task.reward(states)
    assert reward.shape == (task.horizon + 1, 2)
    torch.testing.assert_close(reward[:, 0], torch.full_like(reward[:, 0], -100.0 * 16.0))
    torch.testing.assert_close(reward[:, 1], torch.full_like(reward[:, 1], -2.0 * 5.0))


def test_the_start_hangs_down_and_the_noise_is_sigma_w_over_root_dt(task):
    x0 = task.initial_state(1000, generator=torch.Generator().manual_seed(0))
    assert ((x0[:, 0] - math.pi).abs() <= 0.05).all() and (x0[:, 1].abs() <= 0.05).all()
    assert (x0[:, 2:].abs() <= 0.1).all()
    assert task.dynamics.dt == pytest.approx(0.1)
    torch.testing.assert_close(task.noise_cov, torch.tensor([[0.05**2 / 0.1]], dtype=torch.float64))


def test_the_energy_gap_from_hanging_to_upright_is_m_g_times_the_rise_of_the_centres():
    # two 1 kg links of 1 m on a shoulder 2 m up: centres at 2.5 and 3.5 m upright, 1.5 and
    # 0.5 m hanging, so E*(upright) = 6 g and the gap the swing-up must pump is 4 g (39.24 J)
    g = 9.81
    upright = energy_acrobot()
    assert upright.energy_target == pytest.approx(6 * g, rel=1e-12)
    hanging = upright._kinematics.evaluate(_state(math.pi, 0.0))[1]
    assert float(hanging) == pytest.approx(2 * g, rel=1e-12)
    x = torch.stack([_state(math.pi, 0.0), _state(0.0, 0.0)])
    error = upright.errors(x)["energy"]
    torch.testing.assert_close(error, torch.tensor([(4 * g) ** 2, 0.0], dtype=torch.float64))
