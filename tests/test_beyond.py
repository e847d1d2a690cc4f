"""Options beyond the paper (docs/beyond.md): the entropy-loss bound and time pooling of the fit."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from helpers import compose_config as _compose

from pireps_torch.algorithms import PIREPS, pool_over_time
from pireps_torch.cli import build
from pireps_torch.gaussian import entropy_projection, gaussian_entropy
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import SwingUpTask
from pireps_torch.trainer import Trainer
from pireps_torch.validation import ConfigError

CONF = Path(__file__).resolve().parents[1] / "conf"
F64 = torch.float64


def _swing_up(num_samples=200, seed=0, **policy_kw):
    task = SwingUpTask(num_links=2)
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    policy = LinearGaussianPolicy(**dims, **policy_kw)
    traj = rollout(task, policy, num_samples, generator=torch.Generator().manual_seed(seed))
    return task, policy, traj, dims


class _FitOnly(torch.nn.Module):
    """A policy with a fit but no exploration covariance or batched means."""

    def fit(self, *args):
        return {}


# ---- the entropy projection -------------------------------------------------------------


def test_gaussian_entropy_is_the_closed_form():
    cov = torch.tensor([[[2.0, 0.5], [0.5, 1.0]]], dtype=F64)
    expected = 0.5 * math.log((2 * math.pi * math.e) ** 2 * (2.0 - 0.25))
    torch.testing.assert_close(gaussian_entropy(cov), torch.tensor([expected], dtype=F64))


def test_entropy_projection_water_fills_by_hand():
    # diag(0.01, 0.04) to entropy 0: log det must reach −2 log(2πe). Raising the smaller alone
    # would need τ = e^target / 0.04 > 0.04, so both go to τ = exp(target / 2).
    # diag(1e-6, 1): raising the smaller alone suffices, τ = e^target / 1.
    cov = torch.diag_embed(torch.tensor([[0.01, 0.04], [1e-6, 1.0], [1.0, 4.0]], dtype=F64))
    target = -2 * math.log(2 * math.pi * math.e)
    out = entropy_projection(cov, torch.zeros(3, dtype=F64))
    both = math.exp(target / 2)
    expected = torch.diag_embed(
        torch.tensor([[both, both], [math.exp(target), 1.0], [1.0, 4.0]], dtype=F64)
    )
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-15)
    assert torch.equal(out[2], cov[2])  # already above the bound: unchanged


def test_entropy_projection_meets_the_bound_exactly_and_keeps_the_eigenvectors():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(50, 3, 3, generator=g, dtype=F64)
    cov = a @ a.mT + 1e-4 * torch.eye(3, dtype=F64)
    bound = gaussian_entropy(cov) + torch.rand(50, generator=g, dtype=F64) * 4 - 1
    out = entropy_projection(cov, bound)
    entropy = gaussian_entropy(out)
    raised = bound > gaussian_entropy(cov)
    torch.testing.assert_close(entropy[raised], bound[raised], rtol=0, atol=1e-10)
    torch.testing.assert_close(out[~raised], cov[~raised], rtol=0, atol=0)
    # Σ' commutes with Σ (same eigenvectors) and Σ' ⪰ Σ.
    torch.testing.assert_close(out @ cov, cov @ out, rtol=1e-9, atol=1e-9)
    assert (torch.linalg.eigvalsh(out - cov) > -1e-10).all()


def test_entropy_bound_holds_after_every_update():
    task, policy, _, _ = _swing_up()
    algorithm = PIREPS(num_samples=200, entropy_loss_bound=0.05)
    state, gen = algorithm.init_state(), torch.Generator().manual_seed(3)
    projected = []
    for _ in range(4):
        traj = rollout(task, policy, 200, generator=gen)
        before = gaussian_entropy(policy.cov.clone())
        state, metrics = algorithm.update(task, policy, traj, state)
        assert (gaussian_entropy(policy.cov) >= before - 0.05 - 1e-10).all()
        projected.append(metrics["policy/entropy_projected"])
    assert max(projected) > 0  # the bound was active: the plain fit loses more entropy


def test_entropy_bound_leaves_the_mean_fit_and_an_inactive_bound_unchanged():
    task, _, traj, dims = _swing_up()
    plain, bounded, loose = (LinearGaussianPolicy(**dims) for _ in range(3))
    PIREPS(num_samples=200).update(task, plain, traj, PIREPS().init_state())
    PIREPS(num_samples=200, entropy_loss_bound=0.05).update(
        task, bounded, traj, PIREPS().init_state()
    )
    PIREPS(num_samples=200, entropy_loss_bound=1e6).update(task, loose, traj, PIREPS().init_state())
    assert torch.equal(plain.offset, bounded.offset) and torch.equal(plain.gain, bounded.gain)
    assert not torch.equal(plain.cov, bounded.cov)
    for a, b in zip(plain.state_dict().values(), loose.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_entropy_bound_refuses_a_policy_without_a_covariance():
    task, _, traj, _ = _swing_up(num_samples=20)
    with pytest.raises(ConfigError, match="entropy_loss_bound"):
        PIREPS(num_samples=20, entropy_loss_bound=0.1).update(
            task, _FitOnly(), traj, PIREPS().init_state()
        )


# ---- time pooling of the fit --------------------------------------------------------------


def test_pool_over_time_by_hand():
    # T = 3, N = 1, h = 1: kernel (1, 2, 1) on steps t−1, t, t+1, zero outside 0 … 2.
    x = torch.tensor([[[0.0]], [[1.0]], [[2.0]]], dtype=F64)  # (T, N, n)
    u = 10 * x
    w = torch.ones(3, 1, dtype=F64)
    px, pu, pw = pool_over_time(x, u, w, 1)
    assert px.shape == (3, 3, 1) and pu.shape == (3, 3, 1) and pw.shape == (3, 3)
    torch.testing.assert_close(
        px[:, :, 0], torch.tensor([[0.0, 0, 1], [0, 1, 2], [1, 2, 2]], dtype=F64)
    )
    torch.testing.assert_close(pu, 10 * px)
    expected = torch.tensor(
        [[0, 2 / 3, 1 / 3], [1 / 4, 2 / 4, 1 / 4], [1 / 3, 2 / 3, 0]], dtype=F64
    )
    torch.testing.assert_close(pw, expected)


def test_time_pooling_fits_a_shared_law_from_every_step():
    # One law ũ = k + K x at every step: the pooled fit at each step equals the weighted LS on
    # the neighbouring steps' samples, and recovers the law.
    g = torch.Generator().manual_seed(1)
    T, N, n, m = 6, 400, 3, 2
    k, K = torch.randn(m, generator=g, dtype=F64), torch.randn(m, n, generator=g, dtype=F64)
    x = torch.randn(T, N, n, generator=g, dtype=F64)
    u = k + x @ K.T + 0.1 * torch.randn(T, N, m, generator=g, dtype=F64)
    w = torch.softmax(torch.randn(T, N, generator=g, dtype=F64), dim=-1)
    policy = LinearGaussianPolicy(horizon=T, state_dim=n, action_dim=m)
    policy.fit(*pool_over_time(x, u, w, 2), 0.001 * torch.eye(m, dtype=F64))
    torch.testing.assert_close(policy.gain, K.expand(T, m, n), atol=0.02, rtol=0)
    by_hand = LinearGaussianPolicy(horizon=1, state_dim=n, action_dim=m)
    kernel = torch.tensor([3.0, 2.0, 1.0], dtype=F64)  # step 0 pools steps 0, 1, 2
    w0 = (w[:3] * kernel[:, None]).reshape(1, -1)
    by_hand.fit(
        x[:3].reshape(1, -1, n),
        u[:3].reshape(1, -1, m),
        w0 / w0.sum(),
        0.001 * torch.eye(m, dtype=F64),
    )
    torch.testing.assert_close(policy.gain[:1], by_hand.gain)
    torch.testing.assert_close(policy.offset[:1], by_hand.offset)


def test_time_pooling_zero_is_the_paper_update():
    task, _, traj, dims = _swing_up()
    a, b = LinearGaussianPolicy(**dims), LinearGaussianPolicy(**dims)
    PIREPS(num_samples=200).update(task, a, traj, PIREPS().init_state())
    PIREPS(num_samples=200, time_pooling=0, entropy_loss_bound=None).update(
        task, b, traj, PIREPS().init_state()
    )
    for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y)


def test_pooled_update_keeps_the_dual_identities():
    task, policy, traj, _ = _swing_up()
    algorithm = PIREPS(num_samples=200, time_pooling=2, entropy_loss_bound=0.05)
    _, metrics = algorithm.update(task, policy, traj, algorithm.init_state())
    assert metrics["dual/fallbacks"] == 0
    assert metrics["dual/kl_error_max"] < 1e-6 and metrics["dual/feature_error_max"] < 1e-6


def test_pooled_mean_with_own_covariance_by_hand():
    # pool_covariance=False: the mean is the pooled fit, each Σ_t the weighted residual
    # covariance of step t's own samples around it, minus Σ_ε, floored.
    task, policy, traj, dims = _swing_up()
    algorithm = PIREPS(num_samples=200, time_pooling=2, pool_covariance=False)
    result, _ = algorithm.weights(traj, task.temperature, algorithm.init_state())
    algorithm.update(task, policy, traj, algorithm.init_state())
    pooled = LinearGaussianPolicy(**dims)
    PIREPS(num_samples=200, time_pooling=2).update(task, pooled, traj, PIREPS().init_state())
    torch.testing.assert_close(policy.gain, pooled.gain, rtol=0, atol=0)  # the same pooled mean
    torch.testing.assert_close(policy.offset, pooled.offset, rtol=0, atol=0)
    w = result.weights
    for t in (0, 35, 69):
        r = traj.controls[t] - policy.mean(t, traj.states[t])  # (N, m)
        own = (w[t, :, None] * r).T @ r - task.noise_cov
        evals, evecs = torch.linalg.eigh(own)
        expected = evecs @ torch.diag(evals.clamp_min(policy.min_std**2)) @ evecs.T
        torch.testing.assert_close(policy.cov[t], expected, rtol=1e-10, atol=1e-12)
    assert not torch.equal(policy.cov, pooled.cov)


def test_own_covariance_refuses_a_policy_without_means():
    task, _, traj, _ = _swing_up(num_samples=20)
    with pytest.raises(ConfigError, match="pool_covariance"):
        PIREPS(num_samples=20, time_pooling=1, pool_covariance=False).update(
            task, _FitOnly(), traj, PIREPS().init_state()
        )


# ---- configuration --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("entropy_loss_bound", -0.1, "entropy_loss_bound"),
        ("time_pooling", -1, "time_pooling"),
        ("pool_covariance", "no", "pool_covariance"),
    ],
)
def test_bad_option_values_name_the_value(key, value, match):
    with pytest.raises(ConfigError, match=rf"{match}.*{value}"):
        PIREPS(**{key: value})


def test_beyond_config_composes_to_the_options():
    algorithm = build(_compose("algorithm=pireps_beyond"))["algorithm"]
    assert isinstance(algorithm, PIREPS)
    assert algorithm.entropy_loss_bound == 0.05 and algorithm.time_pooling == 2
    pooled = build(_compose("algorithm=pireps_pooled"))["algorithm"]
    assert pooled.entropy_loss_bound is None and pooled.time_pooling == 2
    paper = build(_compose("algorithm=pireps_paper"))["algorithm"]
    assert paper.entropy_loss_bound is None and paper.time_pooling == 0


@pytest.mark.parametrize(
    ("experiment", "option"),
    [("beyond_default", "pireps_pooled"), ("beyond_low_noise", "pireps_beyond")],
)
def test_beyond_experiments_compose(experiment, option):
    swept = _compose(f"+experiment={experiment}", hydra=True).hydra.sweeper.params
    assert swept["algorithm"] == f"pireps_paper,{option}" and swept["seed"] == "0,1,2"
    for algorithm in ("pireps_paper", option):
        cfg = _compose(f"+experiment={experiment}", f"algorithm={algorithm}")
        parts = build(cfg)
        assert parts["algorithm"].num_samples == 800
        assert cfg.iterations == (400 if experiment == "beyond_default" else 300)
        assert parts["task"].noise_std == (
            0.05 if experiment == "beyond_low_noise" else math.sqrt(0.5)
        )
        assert (parts["algorithm"].time_pooling > 0) == (algorithm == option)


def test_a_resumed_run_with_both_options_equals_the_uninterrupted_one(tmp_path):
    def parts():
        return build(_compose("algorithm=pireps_beyond", "algorithm.num_samples=60"))

    def run(iterations, out, resume_from=None):
        p = parts()
        Trainer(
            **p,
            output_dir=out,
            iterations=iterations,
            eval_every=2,
            eval_samples=20,
            checkpoint_every=1,
            resume_from=resume_from,
        ).run()
        return p["policy"]

    straight = run(4, tmp_path / "straight")
    run(2, tmp_path / "split")
    resumed = run(4, tmp_path / "split", resume_from=tmp_path / "split")
    for a, b in zip(straight.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
