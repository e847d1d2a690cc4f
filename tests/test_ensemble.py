"""The MLP-ensemble model of model-based PI-REPS (pireps_torch.dynamics.ensemble)."""

from __future__ import annotations

import json

import pytest
import torch
from helpers import MODEL_BASED_LQ, interrupt_then_resume
from helpers import compose_config as _compose
from hydra.errors import ConfigCompositionException

from pireps_torch.algorithms import PIREPS
from pireps_torch.algorithms.model_based import PIREPSModelBased
from pireps_torch.algorithms.models import EnsembleModelLearner, LinearModelLearner
from pireps_torch.checkpoint import load_checkpoint, state_from_plain, state_to_plain
from pireps_torch.cli import build, make_trainer
from pireps_torch.dynamics import fit_linear_models
from pireps_torch.dynamics.ensemble import (
    EnsembleDynamics,
    MLPEnsemble,
    encode_inputs,
    fit_ensemble,
)
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import SwingUpTask, double_integrator
from pireps_torch.validation import ConfigError


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _small_fit(states, controls, seed=0, **kwargs):
    options = {"members": 3, "hidden": 16, "steps": 50, "batch_size": 32, "angle_dims": 0}
    return fit_ensemble(states, controls, generator=_generator(seed), **{**options, **kwargs})


@pytest.fixture(scope="module")
def double_link_data():
    """Real double-link transitions under the initial policy (σ_w = √0.5): 60 train, 30 held out."""
    task = SwingUpTask(num_links=2)
    policy = LinearGaussianPolicy(horizon=task.horizon, state_dim=4, action_dim=2)
    generator = _generator(0)
    train, test = (
        rollout(task, policy, 60, generator=generator),
        rollout(task, policy, 30, generator=generator),
    )
    return task, train, test


def test_the_encoding_is_sin_cos_of_the_angles_then_the_rest():
    x, u = torch.tensor([[0.5, -1.0, 2.0, 3.0]]), torch.tensor([[7.0, 8.0]])
    expected = torch.tensor([[0.5, -1.0]]).sin(), torch.tensor([[0.5, -1.0]]).cos()
    torch.testing.assert_close(encode_inputs(x, u, 2), torch.cat([*expected, x[:, 2:], u], -1))
    torch.testing.assert_close(encode_inputs(x, u, 0), torch.cat([x, u], -1))


def test_the_ensemble_fits_the_double_link_far_better_than_per_step_linear_models(double_link_data):
    """The point of the ensemble (docs/model_based.md): one-step error on held-out
    transitions, against the paper's per-step linear models fitted on the same data."""
    task, train, test = double_link_data
    limit = task.dynamics.torque_limit
    inputs, test_inputs = train.controls.clamp(-limit, limit), test.controls.clamp(-limit, limit)
    ensemble = fit_ensemble(train.states, inputs, generator=_generator(1), steps=800, angle_dims=2)
    linear = fit_linear_models(train.states, inputs, time_bandwidth=2.0)
    x, x_next = test.states[:-1], test.states[1:]
    error_ensemble = (ensemble.predict_mean(x, test_inputs) - x_next).norm(dim=-1).mean()
    error_linear = (linear.predict(x, test_inputs) - x_next).norm(dim=-1).mean()
    persistence = (x_next - x).norm(dim=-1).mean()
    assert error_linear > 0.4 * persistence  # the linear models miss much of the change …
    assert error_ensemble < 0.15 * persistence  # … the ensemble little of it (about 0.09)
    assert error_ensemble < 0.3 * error_linear  # about 0.18


def test_a_noise_free_linear_system_is_learned_closely():
    task = double_integrator(horizon=10)
    policy = LinearGaussianPolicy(horizon=10, state_dim=2, action_dim=1, init_std=1.0)
    generator = _generator(2)
    train, test = (
        rollout(task, policy, 200, generator=generator),
        rollout(task, policy, 50, generator=generator),
    )
    ensemble = _small_fit(train.states, train.controls, hidden=32, steps=1500, batch_size=128)
    error = (
        (ensemble.predict_mean(test.states[:-1], test.controls) - test.states[1:])
        .norm(dim=-1)
        .mean()
    )
    change = (test.states[1:] - test.states[:-1]).norm(dim=-1).mean()
    assert error < 0.05 * change


def test_virtual_sample_i_follows_member_i_mod_e(double_link_data):
    _, train, _ = double_link_data
    ensemble = _small_fit(train.states, train.controls, angle_dims=2)
    x, u = train.states[5, :7], train.controls[5, :7]  # 7 samples over 3 members: padding
    members = ensemble.predict_members(x, u)  # (3, 7, 4)
    expected = torch.stack([members[i % 3, i] for i in range(7)])
    torch.testing.assert_close(EnsembleDynamics(ensemble).step(5, x, u), expected)
    torch.testing.assert_close(
        EnsembleDynamics(ensemble).step(5, x[:2], u[:2]), expected[:2]
    )  # fewer than E
    assert not torch.allclose(members[0], members[1])  # the members differ
    # Noise is the residual std per entry; a torque limit clips ũ first.
    noisy = EnsembleDynamics(ensemble, noise_scale=2.0, generator=_generator(3)).step(5, x, u)
    reference = torch.randn(x.shape, generator=_generator(3), dtype=x.dtype)
    torch.testing.assert_close(noisy, expected + 2.0 * ensemble.residual_std * reference)
    limit = torch.tensor([0.5, 0.5], dtype=x.dtype)
    torch.testing.assert_close(
        EnsembleDynamics(ensemble, torque_limit=limit).step(5, x, u),
        EnsembleDynamics(ensemble).step(5, x, u.clamp(-0.5, 0.5)),
    )


def test_the_state_round_trips_and_a_mismatched_warm_start_is_refused(double_link_data):
    _, train, _ = double_link_data
    ensemble = _small_fit(train.states, train.controls, angle_dims=2)
    restored = MLPEnsemble.from_state_dict(state_to_plain(ensemble.state_dict()))
    x, u = train.states[3], train.controls[3]
    assert torch.equal(restored.predict_members(x, u), ensemble.predict_members(x, u))
    # Same data, same generator seed: the same weights (the resume guarantee rests on it).
    again = _small_fit(train.states, train.controls, angle_dims=2)
    assert all(torch.equal(again.weights[k], ensemble.weights[k]) for k in ensemble.weights)
    with pytest.raises(
        ValueError, match=r"cannot warm-start from an ensemble of shape \(3, 8, 16\)"
    ):
        _small_fit(train.states, train.controls, angle_dims=2, previous=ensemble, hidden=32)
    with pytest.raises(ValueError, match="needs the entries"):
        MLPEnsemble.from_state_dict({"w1": ensemble.weights["w1"]})
    with pytest.raises(ValueError, match=r"angle_dims must be in \[0, 4\]"):
        _small_fit(train.states, train.controls, angle_dims=5)
    with pytest.raises(ValueError, match="at least 2 transitions"):
        _small_fit(train.states[:2, :1], train.controls[:1, :1])


# ---- the algorithm with model=ensemble ---------------------------------------------------------

LQ = (
    *MODEL_BASED_LQ,
    "algorithm/model=ensemble",
    "algorithm.model.members=3",
    "algorithm.model.hidden=16",
    "algorithm.model.initial_steps=60",
    "algorithm.model.steps=20",
    "algorithm.model.batch_size=32",
)


def test_fig4b_uses_the_ensemble_and_fig4b_linear_the_papers_models():
    ensemble = build(_compose("+experiment=fig4b", "seed=0"))["algorithm"]
    linear = build(_compose("+experiment=fig4b_linear", "seed=0"))["algorithm"]
    assert isinstance(ensemble.model, EnsembleModelLearner) and isinstance(
        linear.model, LinearModelLearner
    )
    assert (ensemble.updates_per_fit, ensemble.model.members, ensemble.model.angle_dims) == (
        3,
        5,
        2,
    )
    assert (linear.model.time_bandwidth, linear.model.forgetting, linear.updates_per_fit) == (
        2.0,
        0.9,
        3,
    )
    assert ensemble.rollouts_at(1) == linear.rollouts_at(1) == 25
    assert ensemble.pireps.num_samples == linear.pireps.num_samples == 1000


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("algorithm/model=gp",), "Could not find 'algorithm/model/gp'"),
        (
            ("algorithm/model=ensemble", "algorithm.model.time_bandwidth=2"),
            "Key 'time_bandwidth' is not in struct",
        ),
        (
            ("algorithm/model=ensemble", "algorithm.model.members=0"),
            "members must be an integer >= 1, got 0",
        ),
        (
            ("algorithm/model=ensemble", "algorithm.model.learning_rate=0"),
            "learning_rate must be a finite number > 0",
        ),
        (
            ("algorithm/model=ensemble", "algorithm.model.angle_dims=-1"),
            "angle_dims must be an integer >= 0, got -1",
        ),
    ],
)
def test_bad_ensemble_settings_name_the_key(overrides, message):
    with pytest.raises((ConfigError, ConfigCompositionException)) as err:
        build(_compose("algorithm=pireps_model_based", *overrides))
    assert message in str(err.value) + str(err.value.__cause__)


def test_angle_dims_come_from_the_tasks_joint_angles_in_the_configs():
    def angle_dims(*overrides):
        return build(
            _compose("algorithm=pireps_model_based", "algorithm/model=ensemble", *overrides)
        )["algorithm"].model.angle_dims

    assert angle_dims("task=quad_link") == 4 and angle_dims() == 2
    assert angle_dims("task=linear_quadratic") == 0
    assert angle_dims("task=quad_link", "algorithm.model.angle_dims=1") == 1
    assert EnsembleModelLearner().angle_dims == 0  # in Python: explicit


def test_too_many_angle_dims_are_refused_before_the_run():
    with pytest.raises(ConfigError, match=r"angle_dims=5 exceeds the task's state_dim=4"):
        build(
            _compose(
                "algorithm=pireps_model_based",
                "algorithm/model=ensemble",
                "algorithm.model.angle_dims=5",
            )
        )


def test_an_ensemble_run_logs_the_model_and_resumes_exactly(tmp_path):
    cfg = _compose(*LQ, "iterations=5", "checkpoint_every=2", "algorithm.updates_per_fit=2")
    summary = make_trainer(cfg, tmp_path / "reference").run()
    assert summary["status"] == "completed"
    history = json.loads((tmp_path / "reference" / "metrics.json").read_text())["history"]
    assert [row["train/samples"] for row in history] == [0, 10, 14, 18, 22, 26]
    assert "model/disagreement" not in history[1]  # nothing held out before the first fit
    assert all(
        row["model/prediction_error"] > 0 and row["model/disagreement"] > 0 for row in history[2:]
    )
    single = _compose(*LQ, "iterations=2", "algorithm.model.members=1")
    make_trainer(single, tmp_path / "single").run()
    last = json.loads((tmp_path / "single" / "metrics.json").read_text())["history"][-1]
    assert last["model/disagreement"] == 0.0  # one member: no spread (not NaN)
    checkpoint = load_checkpoint(tmp_path / "reference")
    weights = checkpoint["algorithm_state"]["model"]
    assert tuple(weights["w1"].shape) == (3, 3, 16)  # (E, n + m, hidden): no angles here

    interrupt_then_resume(
        cfg, tmp_path / "run", after=3
    )  # resumes from the checkpoint of iteration 2
    resumed = load_checkpoint(tmp_path / "run")
    for key, value in checkpoint["policy_state"].items():
        assert torch.equal(value, resumed["policy_state"][key]), key
    for key, value in weights.items():
        assert torch.equal(value, resumed["algorithm_state"]["model"][key]), key


def test_the_algorithm_state_with_an_ensemble_round_trips():
    learner = EnsembleModelLearner(members=2, hidden=8, initial_steps=10, steps=5, batch_size=16)
    algorithm = PIREPSModelBased(
        pireps=PIREPS(num_samples=50), model=learner, initial_rollouts=3, rollouts_per_iteration=2
    )
    task = double_integrator(horizon=5)
    policy = LinearGaussianPolicy(horizon=5, state_dim=2, action_dim=1)
    state, generator = algorithm.init_state(), _generator(0)
    for iteration in (1, 2):
        traj = rollout(task, policy, algorithm.rollouts_at(iteration), generator=generator)
        state, _ = algorithm.update(task, policy, traj, state)
    restored = state_from_plain(algorithm.init_state(), state_to_plain(state))
    assert set(restored.model) == set(state.model)
    assert all(torch.equal(restored.model[k], state.model[k]) for k in state.model)
