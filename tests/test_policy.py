"""The time-varying linear-Gaussian policy and its weighted maximum-likelihood fit (§2 step 5)."""

from __future__ import annotations

import pytest
import torch

from pireps_torch.checkpoint import CheckpointError, load_policy, save_checkpoint
from pireps_torch.policies import LinearGaussianPolicy, Policy

T, N, n, m = 3, 20000, 3, 2


def _data(seed=0):
    g = torch.Generator().manual_seed(seed)
    offset = torch.randn(T, m, generator=g, dtype=torch.float64)
    gain = torch.randn(T, m, n, generator=g, dtype=torch.float64)
    a = torch.randn(T, m, m, generator=g, dtype=torch.float64)
    policy_cov = a @ a.transpose(-1, -2) + 0.5 * torch.eye(m, dtype=torch.float64)
    noise_cov = torch.diag(torch.tensor([0.3, 0.7], dtype=torch.float64))
    x = torch.randn(T, N, n, generator=g, dtype=torch.float64) * 2 + 1
    chol = torch.linalg.cholesky(policy_cov + noise_cov)
    xi = torch.randn(T, N, m, generator=g, dtype=torch.float64)
    u_total = offset[:, None] + x @ gain.transpose(-1, -2) + xi @ chol.transpose(-1, -2)
    return offset, gain, policy_cov, noise_cov, x, u_total


def _policy(**kw):
    return LinearGaussianPolicy(horizon=T, state_dim=n, action_dim=m, **kw)


def test_is_a_policy():
    assert isinstance(_policy(), Policy)


def test_fit_recovers_known_parameters():
    offset, gain, policy_cov, noise_cov, x, u_total = _data()
    policy = _policy()
    policy.fit(x, u_total, torch.full((T, N), 1.0 / N, dtype=torch.float64), noise_cov)
    assert torch.allclose(policy.gain, gain, atol=0.03)
    assert torch.allclose(policy.offset, offset, atol=0.05)
    # The noise is subtracted: the fitted exploration is the policy's own covariance.
    assert torch.allclose(policy.cov, policy_cov, atol=0.1 * policy_cov.abs().max())


def test_fit_is_exact_weighted_least_squares():
    """Against the normal equations written out independently."""
    _, _, _, noise_cov, x, u_total = _data(1)
    g = torch.Generator().manual_seed(5)
    w = torch.rand(T, N, generator=g, dtype=torch.float64)
    w = w / w.sum(-1, keepdim=True)
    policy = _policy(ridge=0.0)
    policy.fit(x, u_total, w, noise_cov)
    for t in range(T):
        design = torch.cat([torch.ones(N, 1, dtype=torch.float64), x[t]], dim=1)
        sw = w[t].sqrt()[:, None]
        coef = torch.linalg.lstsq(design * sw, u_total[t] * sw).solution  # (n+1, m)
        assert torch.allclose(policy.offset[t], coef[0], atol=1e-8)
        assert torch.allclose(policy.gain[t], coef[1:].T, atol=1e-8)


def test_integer_weights_equal_repeated_samples():
    _, _, _, noise_cov, x, u_total = _data(2)
    x, u_total = x[:, :50], u_total[:, :50]
    counts = torch.randint(1, 4, (50,), generator=torch.Generator().manual_seed(0))
    weighted, repeated = _policy(ridge=0.0), _policy(ridge=0.0)
    w = (counts / counts.sum()).to(torch.float64).expand(T, -1)
    weighted.fit(x, u_total, w, noise_cov)
    xr, ur = x.repeat_interleave(counts, dim=1), u_total.repeat_interleave(counts, dim=1)
    repeated.fit(
        xr, ur, torch.full(xr.shape[:2], 1.0 / xr.shape[1], dtype=torch.float64), noise_cov
    )
    for name in ("offset", "gain", "cov"):
        assert torch.allclose(getattr(weighted, name), getattr(repeated, name), atol=1e-9)


def test_noise_subtraction_never_loses_positive_definiteness():
    _, _, _, _, x, u_total = _data(3)
    huge_noise = 100.0 * torch.eye(m, dtype=torch.float64)  # Cov_w − Σ_ε is negative definite
    policy = _policy(min_std=0.01)
    policy.fit(x, u_total, torch.full((T, N), 1.0 / N, dtype=torch.float64), huge_noise)
    evals = torch.linalg.eigvalsh(policy.cov)
    assert (evals >= 0.01**2 - 1e-12).all()
    torch.linalg.cholesky(policy.cov)  # does not raise


def test_log_prob_is_the_density_of_the_total_control():
    offset, gain, policy_cov, noise_cov, x, u_total = _data(4)
    policy = _policy()
    policy.offset.copy_(offset)
    policy.gain.copy_(gain)
    policy.cov.copy_(policy_cov)
    mean = offset[:, None] + x[:, :10] @ gain.transpose(-1, -2)
    ref = torch.distributions.MultivariateNormal(mean, (policy_cov + noise_cov)[:, None])
    assert torch.allclose(
        policy.log_prob(x[:, :10], u_total[:, :10], noise_cov), ref.log_prob(u_total[:, :10])
    )


def test_sample_has_the_exploration_covariance():
    _, _, policy_cov, _, _x, _ = _data(5)
    policy = _policy()
    policy.cov.copy_(policy_cov)
    u = policy.sample(
        1, torch.zeros(200000, n, dtype=torch.float64), torch.Generator().manual_seed(0)
    )
    assert torch.allclose(torch.cov(u.T), policy_cov[1], atol=0.05)


def test_open_loop_keeps_zero_gains():
    _, _, _, noise_cov, x, u_total = _data(6)
    policy = _policy(feedback=False)
    policy.fit(x, u_total, torch.full((T, N), 1.0 / N, dtype=torch.float64), noise_cov)
    assert (policy.gain == 0).all()
    assert torch.allclose(policy.offset, u_total.mean(1), atol=1e-9)


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    offset, gain, _policy_cov, _, x, _ = _data(7)
    policy = _policy(init_std=0.5, min_std=0.01)
    policy.offset.copy_(offset)
    policy.gain.copy_(gain)
    save_checkpoint(tmp_path / "checkpoint.pt", policy=policy, iteration=3)
    loaded = load_policy(tmp_path)
    assert isinstance(loaded, LinearGaussianPolicy) and loaded.min_std == 0.01
    for t in range(T):
        assert torch.equal(loaded.act(t, x[t]), policy.act(t, x[t]))


class Payload:
    """Any pickled object: weights_only loading must refuse it."""


def test_pickled_checkpoint_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "pireps_torch.checkpoint/1", "obj": Payload()}, path)
    with pytest.raises(CheckpointError, match="refused"):
        load_policy(path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="could not be read"):
        load_policy(tmp_path / "junk.pt")


def test_constructor_validation():
    with pytest.raises(ValueError, match="init_std"):
        _policy(init_std=0.0)
    with pytest.raises(ValueError, match="horizon"):
        LinearGaussianPolicy(horizon=0, state_dim=1, action_dim=1)
