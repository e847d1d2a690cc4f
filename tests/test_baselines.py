"""The paper's baselines (docs/algorithm.md §3): PI² weights, every algorithm config runs, open loop."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from helpers import compose_config as _compose

from pireps_torch.algorithms import PI2, PIREPS, pi2_weights
from pireps_torch.cli import build
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import SwingUpTask
from pireps_torch.trainer import Trainer
from pireps_torch.validation import ConfigError

CONF = Path(__file__).resolve().parents[1] / "conf"
ALGORITHMS = sorted(p.stem for p in (CONF / "algorithm").glob("*.yaml"))
METHODS = sorted(p.stem for p in (CONF / "experiment" / "method").glob("*.yaml"))
OPEN_LOOP = {"pi2_open_loop": "policy=linear_gaussian_open_loop"}
# N per update; model-based PI-REPS's update is its nested PI-REPS on virtual rollouts.
SAMPLES = {"pireps_model_based": "algorithm.pireps.num_samples=60"}


def test_pi2_weights_equal_the_range_scaled_formula_by_hand():
    # S = (0, 1, 3): max 3, range 3, scaled (S − 3)/3 = (−1, −2/3, 0); h = 10.
    values = torch.tensor([[0.0, 1.0, 3.0], [2.0, 2.0, 2.0]], dtype=torch.float64)
    e = [math.exp(-10.0), math.exp(-20.0 / 3.0), 1.0]
    expected = torch.tensor([[v / sum(e) for v in e], [1 / 3, 1 / 3, 1 / 3]], dtype=torch.float64)
    torch.testing.assert_close(pi2_weights(values, 10.0), expected, rtol=1e-12, atol=1e-15)


def test_pi2_weights_ignore_the_scale_and_offset_of_the_values():
    values = torch.randn(5, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(pi2_weights(1e6 * values - 3e7, 10.0), pi2_weights(values, 10.0))


def test_pi2_uses_the_path_values_to_come():
    task = SwingUpTask(num_links=2)
    policy = LinearGaussianPolicy(
        horizon=task.horizon, state_dim=task.state_dim, action_dim=task.action_dim
    )
    traj = rollout(task, policy, 64, generator=torch.Generator().manual_seed(1))
    rewards, log_ratio = traj.rewards.to(torch.float64), traj.log_ratio.to(torch.float64)
    t = 40
    s_t = rewards[t + 1 :].sum(0) / task.temperature - log_ratio[t:].sum(0)  # A_t by its definition
    torch.testing.assert_close(
        PI2(pi2_h=10.0).weights(traj, task.temperature)[t], pi2_weights(s_t, 10.0)
    )


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_algorithm_config_runs_two_iterations(algorithm, tmp_path):
    samples = SAMPLES.get(algorithm, "algorithm.num_samples=60")
    overrides = [f"algorithm={algorithm}", samples, OPEN_LOOP.get(algorithm, "")]
    parts = build(_compose(*filter(None, overrides)))
    policy = parts["policy"]
    before = policy.offset.clone()
    summary = Trainer(
        **parts, output_dir=tmp_path, iterations=2, eval_every=2, eval_samples=20, seed=0
    ).run()
    assert summary["status"] == "completed"
    assert all(math.isfinite(v) for v in summary["final"].values())
    assert not torch.equal(policy.offset, before)  # the fit moved the mean controls
    if algorithm == "pi2_open_loop":
        assert not policy.feedback and torch.count_nonzero(policy.gain) == 0
    else:
        assert torch.count_nonzero(policy.gain) > 0


def test_open_loop_baseline_refuses_a_policy_with_feedback(tmp_path):
    # refused when the parts are put together, before a trainer (or a run directory) exists
    with pytest.raises(ConfigError, match="policy=linear_gaussian_open_loop"):
        build(_compose("algorithm=pi2_open_loop", "algorithm.num_samples=20"))
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("method", METHODS)
def test_every_method_selects_its_algorithm_and_policy(method):
    cfg = _compose(f"+experiment/method={method}")
    parts = build(cfg)
    assert isinstance(parts["algorithm"], PI2 if method.startswith("pi2") else PIREPS)
    assert parts["policy"].feedback == (method != "pi2_open_loop")
    if method.startswith("pireps"):
        assert parts["algorithm"].use_features == (method != "pireps_no_features")
        assert parts["algorithm"].weighting == ("episode" if method == "pireps_episode" else "step")


def test_pireps_update_is_the_shared_fit_of_its_weights():
    """PI-REPS's update = its dual weights + `weighted_ml_update`, as PI² = its weights + the same."""
    task = SwingUpTask(num_links=2)
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    traj = rollout(
        task, LinearGaussianPolicy(**dims), 200, generator=torch.Generator().manual_seed(2)
    )
    algorithm = PIREPS(num_samples=200)
    result, _ = algorithm.weights(traj, task.temperature, algorithm.init_state())
    by_update, by_hand = LinearGaussianPolicy(**dims), LinearGaussianPolicy(**dims)
    algorithm.update(task, by_update, traj, algorithm.init_state())
    by_hand.fit(traj.states[:-1], traj.controls, result.weights, task.noise_cov)
    for a, b in zip(by_update.state_dict().values(), by_hand.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
