"""Model-based PI-REPS (ALGORITHM.md §4): the model learner and the trainer mode."""

from __future__ import annotations

import json

import pytest
import torch
from helpers import compose_config as _compose
from helpers import interrupt_then_resume

from pireps_torch.algorithms.model_based import PIREPSModelBased, VirtualTask
from pireps_torch.checkpoint import load_checkpoint, state_from_plain, state_to_plain
from pireps_torch.dynamics import LearnedLinearDynamics, LinearModels, fit_linear_models
from pireps_torch.dynamics.learned import time_kernel
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import double_integrator
from pireps_torch.train import build, make_trainer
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
    return LinearModels(A=A, B=B, offset=randn(T, N_STATE), noise_cov=noise_cov,
                        effective_samples=torch.zeros(T, dtype=torch.float64))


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
    exact = LinearModels(system.A, system.B, system.offset, 0 * system.noise_cov, system.effective_samples)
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
    assert torch.equal(time_kernel(5, 0.0, dtype=torch.float64, device="cpu"), torch.eye(5, dtype=torch.float64))
    assert torch.allclose(kernel.diagonal(), torch.ones(5, dtype=torch.float64))
    assert kernel[0, 1] == pytest.approx(torch.exp(torch.tensor(-0.5)).item())
    # A constant system is fitted as well with the kernel as without it.
    generator = torch.Generator().manual_seed(2)
    system = _known_system(generator)
    constant = LinearModels(*(v[:1].expand_as(v) for v in (system.A, system.B, system.offset,
                                                           system.noise_cov, system.effective_samples)))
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
        A=task.A.expand(task.horizon, 2, 2), B=task.B.expand(task.horizon, 2, 1),
        offset=torch.zeros(task.horizon, 2, dtype=torch.float64),
        noise_cov=noise.expand(task.horizon, 2, 2), effective_samples=torch.zeros(task.horizon),
    )
    real = VirtualTask(task, LearnedLinearDynamics(truth, generator=torch.Generator().manual_seed(4)))
    policy = LinearGaussianPolicy(horizon=task.horizon, state_dim=2, action_dim=1, init_std=0.5)
    policy.gain.copy_(torch.tensor([[-3.0, -2.0]], dtype=torch.float64).expand(task.horizon, 1, 2))
    data = rollout(real, policy, 300, generator=generator)
    models = fit_linear_models(data.states, data.controls)
    model = VirtualTask(task, LearnedLinearDynamics(models, generator=torch.Generator().manual_seed(5)))
    virtual = rollout(model, policy, 20_000, generator=generator).states
    reference = rollout(real, policy, 20_000, generator=generator).states
    mean_v, mean_r = virtual.mean(1), reference.mean(1)  # (T+1, 2)
    cov_v = torch.einsum("tni,tnj->tij", virtual - mean_v[:, None], virtual - mean_v[:, None]) / 20_000
    cov_r = torch.einsum("tni,tnj->tij", reference - mean_r[:, None], reference - mean_r[:, None]) / 20_000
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
    x, u = torch.zeros(1, N_STATE, dtype=torch.float64), torch.tensor([[5.0, -5.0]], dtype=torch.float64)
    torch.testing.assert_close(clipped.step(0, x, u), plain.step(0, x, torch.tensor([[1.0, -2.0]], dtype=torch.float64)))


# ---- the algorithm and the trainer mode ------------------------------------------------------

LQ = ("task=linear_quadratic", "task.horizon=12", "eval_samples=16", "eval_every=2", "progress=false",
      "algorithm=pireps_model_based", "algorithm.initial_episodes=10", "algorithm.num_samples=4",
      "algorithm.virtual_samples=200")



def test_the_config_builds_the_paper_protocol():
    parts = build(_compose("algorithm=pireps_model_based", "seed=7"))
    algorithm = parts["algorithm"]
    assert isinstance(algorithm, PIREPSModelBased)
    assert (algorithm.rollouts_at(1), algorithm.rollouts_at(2), algorithm.num_samples) == (25, 5, 5)
    assert algorithm.virtual_samples == 1000 and algorithm.seed == 7  # seed follows the run's


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("algorithm.forgetting=1.5", "algorithm.forgetting must be in (0, 1], got 1.5"),
        ("algorithm.forgetting=0", "algorithm.forgetting must be a finite number > 0"),
        ("algorithm.virtual_samples=1", "algorithm.virtual_samples must be an integer >= 2, got 1"),
        ("algorithm.time_bandwidth=-1", "algorithm.time_bandwidth must be a finite number >= 0"),
        ("algorithm.model_noise_scale=-0.5", "algorithm.model_noise_scale must be a finite number >= 0"),
        ("algorithm.initial_episodes=0", "algorithm.initial_episodes must be an integer >= 1, got 0"),
        ("algorithm.kl_bound=0", "algorithm.kl_bound must be a finite number > 0, got 0"),
    ],
)
def test_bad_settings_name_the_key(override, message):
    with pytest.raises(ConfigError) as err:
        build(_compose("algorithm=pireps_model_based", override))
    assert message in str(err.value)


def test_a_run_counts_real_episodes_logs_the_model_and_resumes_exactly(tmp_path):
    cfg = _compose(*LQ, "iterations=5", "checkpoint_every=2", "algorithm.virtual_updates=2",
                   "algorithm.time_bandwidth=1", "algorithm.forgetting=0.8")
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

    interrupt_then_resume(cfg, tmp_path / "run", after=3)  # resumes from the checkpoint of iteration 2
    resumed = load_checkpoint(tmp_path / "run")
    for key, value in checkpoint["policy_state"].items():
        assert torch.equal(value, resumed["policy_state"][key]), key
    for key in ("states", "controls", "batch"):
        assert torch.equal(state[key], resumed["algorithm_state"][key])


def test_the_state_round_trips_through_plain_values():
    algorithm = PIREPSModelBased(initial_episodes=3, num_samples=2, virtual_samples=50)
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
