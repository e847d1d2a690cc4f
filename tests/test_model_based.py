"""Model-based PI-REPS (docs/algorithm.md §4): the model learner and the trainer mode."""

from __future__ import annotations

import json

import pytest
import torch
from helpers import MODEL_BASED_LQ, interrupt_then_resume
from helpers import compose_config as _compose

from pireps_torch.algorithms import PIREPS, PIREPSState
from pireps_torch.algorithms.model_based import VIRTUAL_SEED_STRIDE, PIREPSModelBased, VirtualTask
from pireps_torch.algorithms.models import EnsembleModelLearner, LinearModelLearner, ModelLearner
from pireps_torch.checkpoint import load_checkpoint, state_from_plain, state_to_plain
from pireps_torch.cli import build, make_trainer
from pireps_torch.dynamics import LearnedLinearDynamics, LinearModels, fit_linear_models
from pireps_torch.dynamics.learned import time_kernel
from pireps_torch.gaussian import gaussian_entropy
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import SwingUpTask, Task, double_integrator
from pireps_torch.validation import ConfigError

T, N_STATE, N_ACTION = 6, 3, 2


def _known_system(generator: torch.Generator) -> LinearModels:
    """A time-varying linear-Gaussian system x' = A_t x + B_t ũ + a_t + w, w ~ N(0, Σ_t)."""

    def randn(*shape):
        return torch.randn(*shape, generator=generator, dtype=torch.float64)

    A = torch.eye(N_STATE, dtype=torch.float64) + 0.2 * randn(T, N_STATE, N_STATE)
    B = randn(T, N_STATE, N_ACTION)
    factor = 0.3 * randn(T, N_STATE, N_STATE)
    noise_cov = factor @ factor.mT + 0.05 * torch.eye(N_STATE, dtype=torch.float64)
    return LinearModels(
        A=A,
        B=B,
        offset=randn(T, N_STATE),
        noise_cov=noise_cov,
        effective_samples=torch.zeros(T, dtype=torch.float64),
    )


def _sample(system: LinearModels, num: int, generator: torch.Generator):
    """States (T+1, M, n) and controls (T, M, m) from random states and controls."""
    dynamics = LearnedLinearDynamics(system, generator=generator)
    x = torch.randn(num, N_STATE, generator=generator, dtype=torch.float64)
    states, controls = [x], []
    for t in range(T):
        u = 2.0 * torch.randn(num, N_ACTION, generator=generator, dtype=torch.float64)
        x = dynamics.step(t, x, u)
        states.append(x)
        controls.append(u)
    return torch.stack(states), torch.stack(controls)


def test_the_learner_recovers_a_known_linear_gaussian_system():
    generator = torch.Generator().manual_seed(0)
    system = _known_system(generator)
    states, controls = _sample(system, 20_000, generator)
    fit = fit_linear_models(states, controls, ridge=0.0)
    # Standard errors at M = 20 000: about 0.3/√M·(input scale) ≈ 0.003 for A, B, a; Σ to ~1%.
    torch.testing.assert_close(fit.A, system.A, atol=0.02, rtol=0)
    torch.testing.assert_close(fit.B, system.B, atol=0.01, rtol=0)
    torch.testing.assert_close(fit.offset, system.offset, atol=0.02, rtol=0)
    torch.testing.assert_close(fit.noise_cov, system.noise_cov, atol=0.01, rtol=0.05)
    assert torch.allclose(fit.effective_samples, torch.full((T,), 20_000.0, dtype=torch.float64))


def test_a_noise_free_system_is_fitted_exactly_and_weights_act_as_repetition():
    generator = torch.Generator().manual_seed(1)
    system = _known_system(generator)
    exact = LinearModels(
        system.A, system.B, system.offset, 0 * system.noise_cov, system.effective_samples
    )
    states, controls = _sample(exact, 40, generator)
    fit = fit_linear_models(states, controls, ridge=0.0, min_noise=0.0)
    torch.testing.assert_close(fit.A, system.A)
    torch.testing.assert_close(fit.B, system.B)
    assert fit.noise_cov.abs().max() < 1e-10
    # Integer trajectory weights give the fit of the repeated data.
    states, controls = _sample(system, 30, generator)
    weights = torch.randint(1, 4, (30,), generator=generator).to(torch.float64)
    weighted = fit_linear_models(states, controls, sample_weights=weights)
    index = torch.repeat_interleave(torch.arange(30), weights.long())
    repeated = fit_linear_models(states[:, index], controls[:, index])
    for name in ("A", "B", "offset", "noise_cov"):
        torch.testing.assert_close(getattr(weighted, name), getattr(repeated, name))


def test_the_time_kernel_borrows_from_neighbouring_steps_only():
    kernel = time_kernel(5, 1.0, dtype=torch.float64, device="cpu")
    assert torch.equal(
        time_kernel(5, 0.0, dtype=torch.float64, device="cpu"), torch.eye(5, dtype=torch.float64)
    )
    assert torch.allclose(kernel.diagonal(), torch.ones(5, dtype=torch.float64))
    assert kernel[0, 1] == pytest.approx(torch.exp(torch.tensor(-0.5)).item())
    # A constant system is fitted as well with the kernel as without it.
    generator = torch.Generator().manual_seed(2)
    system = _known_system(generator)
    constant = LinearModels(
        *(
            v[:1].expand_as(v)
            for v in (system.A, system.B, system.offset, system.noise_cov, system.effective_samples)
        )
    )
    states, controls = _sample(constant, 4000, generator)
    fit = fit_linear_models(states, controls, time_bandwidth=2.0)
    torch.testing.assert_close(fit.A, constant.A, atol=0.03, rtol=0)
    assert (fit.effective_samples > 4000 * 2).all()


def test_virtual_rollouts_of_a_fitted_linear_system_match_real_ones_in_mean_and_covariance():
    """Fit on 300 real rollouts of the double integrator (with process noise), then compare
    20 000 virtual and 20 000 real rollouts under the same feedback policy."""
    task = double_integrator()
    generator = torch.Generator().manual_seed(3)
    noise = torch.tensor([[1e-4, 0.0], [0.0, 4e-3]], dtype=torch.float64)
    truth = LinearModels(
        A=task.A.expand(task.horizon, 2, 2),
        B=task.B.expand(task.horizon, 2, 1),
        offset=torch.zeros(task.horizon, 2, dtype=torch.float64),
        noise_cov=noise.expand(task.horizon, 2, 2),
        effective_samples=torch.zeros(task.horizon),
    )
    real = VirtualTask(
        task, LearnedLinearDynamics(truth, generator=torch.Generator().manual_seed(4))
    )
    policy = LinearGaussianPolicy(horizon=task.horizon, state_dim=2, action_dim=1, init_std=0.5)
    policy.gain.copy_(torch.tensor([[-3.0, -2.0]], dtype=torch.float64).expand(task.horizon, 1, 2))
    data = rollout(real, policy, 300, generator=generator)
    models = fit_linear_models(data.states, data.controls)
    model = VirtualTask(
        task, LearnedLinearDynamics(models, generator=torch.Generator().manual_seed(5))
    )
    virtual = rollout(model, policy, 20_000, generator=generator).states
    reference = rollout(real, policy, 20_000, generator=generator).states
    mean_v, mean_r = virtual.mean(1), reference.mean(1)  # (T+1, 2)
    cov_v = (
        torch.einsum("tni,tnj->tij", virtual - mean_v[:, None], virtual - mean_v[:, None]) / 20_000
    )
    cov_r = (
        torch.einsum("tni,tnj->tij", reference - mean_r[:, None], reference - mean_r[:, None])
        / 20_000
    )
    spread = cov_r.diagonal(dim1=-2, dim2=-1).sqrt()  # (T+1, 2)
    assert ((mean_v - mean_r).abs()[1:] / spread[1:]).max() < 0.1
    scale = (spread[:, :, None] * spread[:, None, :])[1:]
    assert ((cov_v - cov_r).abs()[1:] / scale).max() < 0.1
    assert ((cov_v - cov_r).abs()[1:] / scale).max() > 0  # not trivially the same samples


def test_saturated_controls_are_clipped_before_the_model():
    system = _known_system(torch.Generator().manual_seed(6))
    limit = torch.tensor([1.0, 2.0], dtype=torch.float64)
    clipped = LearnedLinearDynamics(system, noise_scale=0.0, torque_limit=limit)
    plain = LearnedLinearDynamics(system, noise_scale=0.0)
    x, u = (
        torch.zeros(1, N_STATE, dtype=torch.float64),
        torch.tensor([[5.0, -5.0]], dtype=torch.float64),
    )
    torch.testing.assert_close(
        clipped.step(0, x, u), plain.step(0, x, torch.tensor([[1.0, -2.0]], dtype=torch.float64))
    )


# ---- the algorithm and the trainer mode ------------------------------------------------------

LQ = MODEL_BASED_LQ


def test_the_config_builds_the_paper_protocol():
    parts = build(_compose("algorithm=pireps_model_based", "seed=7"))
    algorithm = parts["algorithm"]
    assert isinstance(algorithm, PIREPSModelBased)
    assert (algorithm.rollouts_at(1), algorithm.rollouts_at(2), algorithm.num_samples) == (25, 5, 5)
    assert algorithm.seed == 7  # follows the run's
    # The inner PI-REPS is algorithm/pireps with the paper's 1000 virtual rollouts per update.
    assert isinstance(algorithm.pireps, PIREPS) and algorithm.pireps.num_samples == 1000
    assert (algorithm.pireps.kl_bound, algorithm.pireps.weighting) == (0.9, "step")
    assert isinstance(algorithm.model, LinearModelLearner) and isinstance(
        algorithm.model, ModelLearner
    )
    assert (algorithm.model.ridge, algorithm.model.forgetting, algorithm.model.noise_scale) == (
        1e-6,
        1.0,
        1.0,
    )
    # ũ saturates at the task's torque limit; a task without one has none.
    assert algorithm.torque_limit == 10.0 and algorithm.limit(parts["task"]).tolist() == [
        10.0,
        10.0,
    ]
    lq = build(_compose("algorithm=pireps_model_based", "task=linear_quadratic"))
    assert lq["algorithm"].torque_limit is None and lq["algorithm"].limit(lq["task"]) is None
    # A task that clips the command before the noise has dynamics that do not saturate.
    toolbox = build(_compose("algorithm=pireps_model_based", "task=double_link_toolbox"))
    assert toolbox["algorithm"].limit(toolbox["task"]) is None


def test_the_pireps_options_work_through_the_model_based_path(tmp_path):
    """algorithm.pireps is a full PI-REPS: time pooling and the entropy bound act on the
    virtual update exactly as they do on a real one."""
    cfg = _compose(
        *LQ,
        "iterations=2",
        "algorithm.pireps.time_pooling=2",
        "algorithm.pireps.entropy_loss_bound=0.01",
    )
    parts = build(cfg)
    algorithm, task, policy = parts["algorithm"], parts["task"], parts["policy"]
    assert (algorithm.pireps.time_pooling, algorithm.pireps.entropy_loss_bound) == (2, 0.01)
    state = algorithm.init_state()
    traj = rollout(
        task, policy, algorithm.rollouts_at(1), generator=torch.Generator().manual_seed(0)
    )
    before = policy.cov.clone()
    state, metrics = algorithm.update(task, policy, traj, state)
    # The entropy bound's own metric, and its guarantee on every step's exploration.
    assert "policy/entropy_projected" in metrics
    loss = gaussian_entropy(before) - gaussian_entropy(policy.cov)
    assert (loss <= 0.01 + 1e-9).all()
    # The same update by hand: the virtual rollouts the algorithm sampled, then PIREPS with
    # these options on them, fitted with the pooled weights.
    reference = LinearGaussianPolicy(horizon=task.horizon, state_dim=2, action_dim=1)
    model = algorithm.model.load(state.model)
    generator = torch.Generator().manual_seed(algorithm.seed * VIRTUAL_SEED_STRIDE + 0)
    dynamics = algorithm.model.dynamics(
        model, torque_limit=None, dt=task.dynamics.dt, state_bounds=None, generator=generator
    )
    virtual = rollout(VirtualTask(task, dynamics), reference, 200, generator=generator)
    PIREPS(num_samples=200, time_pooling=2, entropy_loss_bound=0.01).update(
        task, reference, virtual, PIREPSState()
    )
    for key, value in reference.state_dict().items():
        assert torch.equal(value, policy.state_dict()[key]), key
    plain = PIREPS(num_samples=200)
    unpooled = LinearGaussianPolicy(horizon=task.horizon, state_dim=2, action_dim=1)
    plain.update(task, unpooled, virtual, PIREPSState())
    assert not torch.equal(unpooled.gain, policy.gain)  # the options did change the fit


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("algorithm.model.forgetting=1.5", "forgetting must be in (0, 1], got 1.5"),
        ("algorithm.model.forgetting=0", "forgetting must be a finite number > 0"),
        ("algorithm.pireps.num_samples=1", "num_samples must be an integer >= 2, got 1"),
        ("algorithm.model.time_bandwidth=-1", "time_bandwidth must be a finite number >= 0"),
        ("algorithm.model.noise_scale=-0.5", "noise_scale must be a finite number >= 0"),
        (
            "algorithm.initial_rollouts=0",
            "algorithm.initial_rollouts must be an integer >= 1, got 0",
        ),
        ("algorithm.updates_per_fit=0", "algorithm.updates_per_fit must be an integer >= 1, got 0"),
        ("algorithm.pireps.kl_bound=0", "kl_bound must be a finite number > 0, got 0"),
        ("algorithm.torque_limit=-1", "algorithm.torque_limit must be a finite number > 0, got -1"),
        (
            "algorithm.torque_limit=[1.0,0]",
            "algorithm.torque_limit[1] must be a finite number > 0, got 0",
        ),
        (
            "algorithm.torque_limit=[1.0,2.0,3.0]",
            "torque_limit has 3 entries but the task has action_dim=2",
        ),
    ],
)
def test_bad_settings_name_the_key(override, message):
    with pytest.raises(ConfigError) as err:
        build(_compose("algorithm=pireps_model_based", override))
    assert message in str(err.value)


def test_a_learner_that_is_not_one_is_refused():
    with pytest.raises(ConfigError, match="model must be a ModelLearner"):
        PIREPSModelBased(model=PIREPS())


def test_the_virtual_task_is_the_real_one_with_the_models_dynamics():
    task = SwingUpTask(num_links=2, clip_command=True)
    dynamics = LearnedLinearDynamics(_known_system(torch.Generator().manual_seed(0)))
    virtual = VirtualTask(task, dynamics)
    assert isinstance(virtual, Task) and virtual.dynamics is dynamics
    assert (virtual.horizon, virtual.temperature, virtual.state_dim, virtual.action_dim) == (
        70,
        1.0,
        4,
        2,
    )
    assert virtual.noise_cov is task.noise_cov and virtual.clip_command is True
    assert torch.equal(virtual.torque_limit, task.torque_limit)
    generator = torch.Generator().manual_seed(1)
    x0 = virtual.initial_state(3, generator)
    assert torch.equal(x0, task.initial_state(3, torch.Generator().manual_seed(1)))
    states = torch.randn(71, 3, 4, dtype=torch.float64, generator=generator)
    assert torch.equal(virtual.reward(states), task.reward(states))
    assert not hasattr(virtual, "balance_rms")  # nothing beyond the Task protocol is forwarded


def test_the_learners_describe_themselves():
    for learner in (
        LinearModelLearner(ridge=1e-3, forgetting=0.5),
        EnsembleModelLearner(members=2, angle_dims=1, learning_rate=0.01),
    ):
        again = type(learner)(**learner.constructor_arguments())
        assert again.constructor_arguments() == learner.constructor_arguments()
    assert LinearModelLearner(ridge=1e-3).constructor_arguments()["ridge"] == 1e-3


def test_a_run_counts_real_episodes_logs_the_model_and_resumes_exactly(tmp_path):
    cfg = _compose(
        *LQ,
        "iterations=5",
        "checkpoint_every=2",
        "algorithm.updates_per_fit=2",
        "algorithm.model.time_bandwidth=1",
        "algorithm.model.forgetting=0.8",
    )
    summary = make_trainer(cfg, tmp_path / "reference").run()
    assert summary["status"] == "completed"
    history = json.loads((tmp_path / "reference" / "metrics.json").read_text())["history"]
    assert [row["train/samples"] for row in history] == [0, 10, 14, 18, 22, 26]
    assert "model/prediction_error" not in history[1]  # nothing held out before the first fit
    assert all(row["model/prediction_error"] > 0 for row in history[2:])
    assert history[-1]["model/real_episodes"] == 26
    checkpoint = load_checkpoint(tmp_path / "reference")
    state = checkpoint["algorithm_state"]
    assert tuple(state["states"].shape) == (13, 26, 2) and state["updates"] == 10
    assert tuple(state["model"]["A"].shape) == (12, 2, 2)  # the last fit, kept for the next update
    assert state["batch"].tolist() == [0] * 10 + [1] * 4 + [2] * 4 + [3] * 4 + [4] * 4

    interrupt_then_resume(
        cfg, tmp_path / "run", after=3
    )  # resumes from the checkpoint of iteration 2
    resumed = load_checkpoint(tmp_path / "run")
    for key, value in checkpoint["policy_state"].items():
        assert torch.equal(value, resumed["policy_state"][key]), key
    for key in ("states", "controls", "batch"):
        assert torch.equal(state[key], resumed["algorithm_state"][key])


def test_the_state_round_trips_through_plain_values():
    algorithm = PIREPSModelBased(
        pireps=PIREPS(num_samples=50), initial_rollouts=3, rollouts_per_iteration=2
    )
    task = double_integrator(horizon=5)
    policy = LinearGaussianPolicy(horizon=5, state_dim=2, action_dim=1)
    state = algorithm.init_state()
    generator = torch.Generator().manual_seed(0)
    for iteration in (1, 2):
        traj = rollout(task, policy, algorithm.rollouts_at(iteration), generator=generator)
        state, _ = algorithm.update(task, policy, traj, state)
    restored = state_from_plain(algorithm.init_state(), state_to_plain(state))
    assert torch.equal(restored.states, state.states) and restored.updates == state.updates == 2
    assert restored.num_real == 5 and restored.pireps == state.pireps
