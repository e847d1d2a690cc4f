"""Every policy family against the protocol: recovery, weights as repetition, PD, round trip.

The linear-Gaussian policy's exact checks live in test_policy.py; here the MLP and the
Gaussian mixture are held to the same specification (docs/algorithm.md §2 step 5), within
tolerance where the fit is iterative.
"""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_module

from pireps_torch.checkpoint import load_policy, save_checkpoint
from pireps_torch.cli import build
from pireps_torch.policies import LinearGaussianPolicy, MixturePolicy, MLPPolicy, Policy

F64 = torch.float64
T, n, m = 3, 2, 2
NOISE = torch.diag(torch.tensor([0.05, 0.08], dtype=F64))

FAMILIES = {
    "linear_gaussian": lambda **kw: LinearGaussianPolicy(
        horizon=T, state_dim=n, action_dim=m, **kw
    ),
    "mlp": lambda **kw: MLPPolicy(
        horizon=T,
        state_dim=n,
        action_dim=m,
        **{"hidden_sizes": [16, 16], "epochs": 20, "batch_size": 1024, **kw},
    ),
    "mixture": lambda **kw: MixturePolicy(
        horizon=T, state_dim=n, action_dim=m, num_components=2, **kw
    ),
}


def _uniform(shape):
    return torch.full(shape, 1.0 / shape[-1], dtype=F64)


def _random_data(N=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(T, N, n, generator=g, dtype=F64)
    u = torch.sin(2 * x[..., :1]) + 0.5 * x + 0.3 * torch.randn(T, N, m, generator=g, dtype=F64)
    w = torch.rand(T, N, generator=g, dtype=F64)
    return x, u, w / w.sum(-1, keepdim=True)


@pytest.mark.parametrize("family", FAMILIES)
def test_is_a_policy_with_batched_shapes(family):
    policy = FAMILIES[family]()
    assert isinstance(policy, Policy)
    x, u, w = _random_data()
    policy.fit(x, u, w, NOISE)
    assert policy.log_prob(x, u, NOISE).shape == (T, 400)
    assert policy.log_prob(
        x[:, :6].reshape(T, 2, 3, n), u[:, :6].reshape(T, 2, 3, m), NOISE
    ).shape == (T, 2, 3)
    g = torch.Generator().manual_seed(0)
    assert policy.sample(1, x[1], g).shape == (400, m)
    assert policy.act(2, x[2, :5]).shape == (5, m)
    assert torch.equal(policy.act(2, x[2, :5]), policy.mean(2, x[2, :5]))


@pytest.mark.parametrize("family", FAMILIES)
def test_noise_subtraction_never_loses_positive_definiteness(family):
    x, u, w = _random_data(seed=1)
    policy = FAMILIES[family](min_std=0.01)
    policy.fit(x, u, w, 100.0 * torch.eye(m, dtype=F64))  # Cov_w − Σ_ε is negative definite
    evals = torch.linalg.eigvalsh(policy.cov)
    assert (evals >= 0.01**2 - 1e-12).all()
    torch.linalg.cholesky(policy.cov)  # does not raise
    assert torch.isfinite(policy.log_prob(x, u, NOISE)).all()


@pytest.mark.parametrize("family", FAMILIES)
def test_checkpoint_round_trip_gives_identical_actions(family, tmp_path):
    x, u, w = _random_data(seed=2)
    policy = FAMILIES[family]()
    policy.fit(x, u, w, NOISE)
    save_checkpoint(tmp_path / "checkpoint.pt", policy=policy, iteration=1)
    loaded = load_policy(tmp_path)
    assert type(loaded) is type(policy)
    assert loaded.constructor_arguments() == policy.constructor_arguments()
    for t in range(T):
        assert torch.equal(loaded.act(t, x[t]), policy.act(t, x[t]))
    assert torch.equal(loaded.log_prob(x, u, NOISE), policy.log_prob(x, u, NOISE))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(loaded.sample(0, x[0], g1), policy.sample(0, x[0], g2))


@pytest.mark.parametrize("family", ["mlp", "mixture"])
def test_fit_is_deterministic_given_the_seed(family):
    x, u, w = _random_data(seed=4)
    a, b = FAMILIES[family](seed=7), FAMILIES[family](seed=7)
    for _ in range(2):  # the second fit is warm-started and draws from the next stream
        a.fit(x, u, w, NOISE)
        b.fit(x, u, w, NOISE)
    for (name, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), name


# ------------------------------------------------------------------ MLP


def _mlp_data(N=2000, seed=0):
    """ũ = μ(x, t) + ξ, ξ ~ N(0, Σ_π + Σ_ε), with a smooth nonlinear time-varying μ."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(T, N, n, generator=g, dtype=F64) * 4 - 2
    tau = torch.arange(T, dtype=F64)[:, None, None] / (T - 1)
    mu = torch.cat(
        [torch.sin(x[..., :1]) * (1 + tau[..., 0:1]), 0.5 * x[..., 1:] ** 2 - tau[..., 0:1]], -1
    )
    policy_cov = torch.tensor([[0.09, 0.02], [0.02, 0.04]], dtype=F64)
    u = (
        mu
        + torch.randn(T, N, m, generator=g, dtype=F64) @ torch.linalg.cholesky(policy_cov + NOISE).T
    )
    return x, u, mu, policy_cov


def test_mlp_fit_recovers_a_nonlinear_time_varying_policy():
    x, u, mu, policy_cov = _mlp_data()
    policy = MLPPolicy(
        horizon=T,
        state_dim=n,
        action_dim=m,
        hidden_sizes=[16, 16],
        epochs=100,
        batch_size=2000,
        learning_rate=1e-2,
        seed=0,
    )
    policy.fit(x, u, _uniform((T, x.shape[1])), NOISE)
    error = (policy.means(x) - mu).pow(2).mean().sqrt()
    assert error < 0.08, error  # the data's own noise std is ≈ 0.35, the mean's range ≈ 4
    # Σ_t = Cov_w(ũ − μ_θ) − Σ_ε: the policy's own covariance, the noise removed.
    assert torch.allclose(policy.cov, policy_cov.expand(T, m, m), atol=0.02)


def test_mlp_integer_weights_equal_repeated_samples():
    x, u, _ = _random_data(N=60, seed=5)
    counts = torch.randint(1, 4, (60,), generator=torch.Generator().manual_seed(0))
    kw = {"hidden_sizes": [8], "epochs": 30, "batch_size": 0, "seed": 3}
    weighted, repeated = FAMILIES["mlp"](**kw), FAMILIES["mlp"](**kw)
    weighted.fit(x, u, (counts / counts.sum()).to(F64).expand(T, -1), NOISE)
    xr, ur = x.repeat_interleave(counts, dim=1), u.repeat_interleave(counts, dim=1)
    repeated.fit(xr, ur, _uniform(xr.shape[:2]), NOISE)
    for (name, a), b in zip(
        weighted.state_dict().items(), repeated.state_dict().values(), strict=True
    ):
        assert torch.allclose(a.to(F64), b.to(F64), atol=1e-9), name


def test_mlp_restandardisation_keeps_the_function():
    x, u, w = _random_data(seed=6)
    policy = FAMILIES["mlp"]()
    policy.fit(x, u, w, NOISE)
    before = policy.means(x).detach()
    with torch.no_grad():
        policy._restandardise(3 * x + 1, 2 * u - 5, w)
    assert torch.allclose(policy.means(x).detach(), before, atol=1e-12)


def test_mlp_early_stopping_and_shared_exploration():
    x, u, w = _random_data(seed=7)
    policy = FAMILIES["mlp"](validation_fraction=0.25, patience=1, exploration="shared")
    metrics = policy.fit(x, u, w, NOISE)
    assert 1 <= metrics["fit_epochs"] <= 20
    assert torch.equal(policy.cov[0], policy.cov[2])


def test_mlp_sample_has_the_exploration_covariance():
    x, u, w = _random_data(seed=8)
    policy = FAMILIES["mlp"]()
    policy.fit(x, u, w, NOISE)
    state = torch.zeros(100000, n, dtype=F64)
    draws = policy.sample(1, state, torch.Generator().manual_seed(0)) - policy.mean(1, state)
    assert torch.allclose(torch.cov(draws.T), policy.cov[1], atol=0.01)


# ------------------------------------------------------------------ mixture


def _mixture_data(N=4000, seed=0):
    """Two linear experts, gated by the cluster x comes from (x_1 around ±2)."""
    g = torch.Generator().manual_seed(seed)
    right = torch.rand(T, N, generator=g) < 0.4
    x = torch.randn(T, N, n, generator=g, dtype=F64) * 0.5
    x[..., 0] += torch.where(right, 2.0, -2.0).to(F64)
    offset = torch.tensor([[1.0, 0.0], [-2.0, 1.0]], dtype=F64)  # (K, m)
    gain = torch.tensor(
        [[[0.5, 0.0], [0.0, -1.0]], [[-1.0, 0.3], [0.2, 0.0]]], dtype=F64
    )  # (K, m, n)
    policy_cov = torch.stack(
        [0.04 * torch.eye(m, dtype=F64), torch.tensor([[0.09, 0.03], [0.03, 0.05]], dtype=F64)]
    )
    k = right.long()
    mean = offset[k] + (gain[k] @ x[..., None])[..., 0]
    u = (
        mean
        + (
            torch.linalg.cholesky(policy_cov + NOISE)[k]
            @ torch.randn(T, N, m, 1, generator=g, dtype=F64)
        )[..., 0]
    )
    return x, u, offset, gain, policy_cov, torch.tensor([0.6, 0.4], dtype=F64)


def test_mixture_fit_recovers_known_experts():
    x, u, offset, gain, policy_cov, mix = _mixture_data()
    policy = MixturePolicy(horizon=T, state_dim=n, action_dim=m, num_components=2, seed=1)
    policy.fit(x, u, _uniform((T, x.shape[1])), NOISE)
    # Components are identified up to order: sort them by their gate's state mean.
    order = policy.state_mean[..., 0].argsort(dim=1)  # (T, K): left cluster first

    def take(buf):
        return buf.gather(1, order.reshape(T, 2, *([1] * (buf.ndim - 2))).expand_as(buf))

    assert torch.allclose(take(policy.offset), offset.expand(T, -1, -1), atol=0.08)
    assert torch.allclose(take(policy.gain), gain.expand(T, -1, -1, -1), atol=0.04)
    assert torch.allclose(take(policy.cov), policy_cov.expand(T, -1, -1, -1), atol=0.015)
    assert torch.allclose(take(policy.log_weight).exp(), mix.expand(T, -1), atol=0.03)


def test_mixture_with_one_component_is_the_linear_gaussian_fit():
    x, u, w = _random_data(seed=9)
    mixture = MixturePolicy(horizon=T, state_dim=n, action_dim=m, num_components=1, ridge=1e-8)
    linear = LinearGaussianPolicy(horizon=T, state_dim=n, action_dim=m, ridge=1e-8)
    mixture.fit(x, u, w, NOISE)
    linear.fit(x, u, w, NOISE)
    assert torch.allclose(mixture.offset[:, 0], linear.offset, atol=1e-10)
    assert torch.allclose(mixture.gain[:, 0], linear.gain, atol=1e-10)
    assert torch.allclose(mixture.cov[:, 0], linear.cov, atol=1e-10)
    assert torch.allclose(mixture.log_prob(x, u, NOISE), linear.log_prob(x, u, NOISE), atol=1e-10)


def test_mixture_integer_weights_equal_repeated_samples():
    """EM from the same start: each E- and M-step treats weights as repetition."""
    x, u, _, _, _, _ = _mixture_data(N=80, seed=3)
    counts = torch.randint(1, 4, (80,), generator=torch.Generator().manual_seed(0))
    start = MixturePolicy(horizon=T, state_dim=n, action_dim=m, num_components=2, em_iterations=3)
    start.fit(x, u, _uniform((T, 80)), NOISE)
    weighted = MixturePolicy(horizon=T, state_dim=n, action_dim=m, num_components=2)
    repeated = MixturePolicy(horizon=T, state_dim=n, action_dim=m, num_components=2)
    weighted.load_state_dict(start.state_dict())
    repeated.load_state_dict(start.state_dict())
    weighted.fit(x, u, (counts / counts.sum()).to(F64).expand(T, -1), NOISE)
    xr, ur = x.repeat_interleave(counts, dim=1), u.repeat_interleave(counts, dim=1)
    repeated.fit(xr, ur, _uniform(xr.shape[:2]), NOISE)
    for (name, a), b in zip(
        weighted.state_dict().items(), repeated.state_dict().values(), strict=True
    ):
        assert torch.allclose(a, b, atol=1e-9), name


def test_mixture_sample_picks_experts_by_their_gates():
    x, u, *_ = _mixture_data(seed=4)
    policy = MixturePolicy(
        horizon=T,
        state_dim=n,
        action_dim=m,
        num_components=2,
        min_std=1e-3,
        deterministic_action="expert",
    )
    policy.fit(x, u, _uniform((T, x.shape[1])), NOISE)
    state = torch.tensor([[0.0, 0.0]], dtype=F64).expand(200000, n)  # between the clusters
    gates = policy.gates(0, state[:1])[0]
    draws = policy.sample(0, state, torch.Generator().manual_seed(0))
    experts = policy.offset[0]  # at x = 0 each expert's mean is its offset
    nearest = torch.cdist(draws, experts).argmin(-1)
    share = torch.bincount(nearest, minlength=2).to(F64) / draws.shape[0]
    assert torch.allclose(share, gates, atol=0.01)
    # The deterministic command commits to the most probable expert; "mean" averages them.
    assert torch.allclose(policy.act(0, state[:1])[0], experts[gates.argmax()])
    policy.deterministic_action = "mean"
    assert torch.allclose(policy.act(0, state[:1])[0], gates @ experts)


def test_mixture_dead_components_are_reseeded():
    x, u, w = _random_data(seed=10)
    policy = MixturePolicy(horizon=T, state_dim=n, action_dim=m, num_components=3, em_iterations=5)
    policy.fit(x, u, w, NOISE)
    with torch.no_grad():
        policy.log_weight[:, 2] = -50.0  # component 2 has died at every step
    metrics = policy.fit(x, u, w, NOISE)
    assert metrics["reseeded"] == T
    assert (policy.log_weight.exp() > 1e-3).all()


# ------------------------------------------------------------------ configs


@pytest.mark.parametrize(
    ("name", "cls"),
    [("linear_gaussian", LinearGaussianPolicy), ("mlp", MLPPolicy), ("mixture", MixturePolicy)],
)
def test_policy_configs_build_and_rebuild_from_plain_kwargs(name, cls, tmp_path):
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"policy={name}", "seed=4"])
    parts = build(cfg)
    assert type(parts["policy"]) is cls
    kwargs = parts["policy"].constructor_arguments()
    assert all(isinstance(v, (int, float, str, bool, list)) for v in kwargs.values()), kwargs
    save_checkpoint(tmp_path / "checkpoint.pt", policy=parts["policy"], iteration=0)
    loaded = load_policy(tmp_path)
    x = parts["task"].initial_state(5, torch.Generator().manual_seed(0))
    assert torch.equal(loaded.act(0, x), parts["policy"].act(0, x))
