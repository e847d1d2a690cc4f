"""The fast paths compute what the plain ones do (docs/performance.md): the column form of the
dynamics against the batched LU solve, torch.compile against eager (slow: ``pytest -m slow``),
the compile fallback, and the batched, compacted dual against one problem at a time."""

from __future__ import annotations

import logging
import math

import pytest
import torch

from pireps_torch.algorithms.dual import solve_dual
from pireps_torch.algorithms.features import state_features
from pireps_torch.dynamics import NLinkPendulum, fused, nlink
from pireps_torch.gaussian import log_density, standard_normal
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import RolloutDiverged, rollout
from pireps_torch.tasks import SwingUpTask

ODD = {  # nothing uniform, as in test_dynamics
    "link_lengths": [0.8, 1.3, 0.6, 1.1, 0.9, 1.0, 0.7],
    "link_masses": [1.2, 0.7, 1.5, 0.9, 1.1, 0.8, 1.0],
    "com_fractions": [0.4, 0.65, 0.5, 0.3, 0.55, 0.45, 0.6],
    "inertias": [0.05, 0.11, 0.03, 0.08, 0.06, 0.07, 0.04],
    "friction": [0.02, 0.05, 0.01, 0.03, 0.02, 0.04, 0.01],
}


def chain(n: int, **kwargs) -> NLinkPendulum:
    return NLinkPendulum(num_links=n, dt=0.066, **{k: v[:n] for k, v in ODD.items()}, **kwargs)


def states(num: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(num, n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    qd = torch.randn(num, n, generator=g, dtype=torch.float64) * 2
    tau = torch.randn(num, n, generator=g, dtype=torch.float64) * 3
    return torch.cat((q, qd), -1), tau


def batched_lu_step(system: NLinkPendulum, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """The eager n-link substep loop of nlink.py (batched LU solve), whatever the batch size."""
    saved = nlink._COLUMNS_MIN_BATCH
    nlink._COLUMNS_MIN_BATCH = 10**12
    try:
        return system._advance(x, tau)
    finally:
        nlink._COLUMNS_MIN_BATCH = saved


@pytest.mark.parametrize("n", [1, 3, 4, 7])
def test_unrolled_cholesky_equals_the_batched_solve(n):
    system = chain(n)
    x, tau = states(64, n, seed=n)
    q, qd = x[:, :n], x[:, n:]
    expected = system.forward_dynamics(q, qd, tau)  # the batched LU solve for n != 2
    columns = fused.chain_accel(q.unbind(-1), qd.unbind(-1), tau.unbind(-1), system._coefficients)
    got = torch.stack(columns, -1)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12 * expected.abs().max())


def test_closed_form_double_link_equals_the_general_chain():
    system = chain(2)
    x, tau = states(64, 2, seed=5)
    cols = x[:, :2].unbind(-1), x[:, 2:].unbind(-1), tau.unbind(-1)
    closed = torch.stack(fused.two_link_accel(*cols, system._coefficients), -1)
    general = torch.stack(fused.chain_accel(*cols, system._coefficients), -1)
    torch.testing.assert_close(closed, general, rtol=1e-12, atol=1e-11)


@pytest.mark.parametrize("integrator", ["semi_implicit_euler", "euler", "rk4"])
@pytest.mark.parametrize("n", [3, 4])
def test_column_step_equals_the_batched_step(n, integrator):
    """Large batches take the column form eagerly: the same map as the batched LU loop."""
    system = chain(n, integrator=integrator, substeps=5)
    x, tau = states(32, n, seed=10 + n)
    expected = batched_lu_step(system, x, tau)
    got = fused.advance(
        x, tau, system._coefficients, integrator=integrator, substeps=5, h=system.dt / 5
    )
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-11)


def test_large_batches_take_the_column_path_and_agree():
    system = chain(4, torque_limit=20.0)
    x, tau = states(nlink._COLUMNS_MIN_BATCH, 4, seed=20)
    whole = system.step(0, x, tau)  # column form
    parts = torch.cat(
        [system.step(0, xs, us) for xs, us in zip(x.split(1000), tau.split(1000), strict=True)]
    )
    torch.testing.assert_close(whole, parts, rtol=1e-12, atol=1e-11)


@pytest.fixture
def fresh_compile_state():
    saved = fused.CompiledAdvance._compiled, fused.CompiledAdvance.failed
    fused.CompiledAdvance._compiled, fused.CompiledAdvance.failed = {}, False
    yield
    fused.CompiledAdvance._compiled, fused.CompiledAdvance.failed = saved


def test_compile_failure_falls_back_to_eager_and_says_so(monkeypatch, caplog, fresh_compile_state):
    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler on this machine")

    monkeypatch.setattr(torch, "compile", broken)
    x, tau = states(16, 2, seed=30)
    eager = chain(2).step(0, x, tau)
    with caplog.at_level(logging.WARNING, logger="pireps_torch.dynamics.fused"):
        got = chain(2, compile=True).step(0, x, tau)
        again = chain(2, compile=True).step(0, x, tau)
    assert torch.equal(got, eager) and torch.equal(again, eager)
    warnings = [r for r in caplog.records if "falling back to eager" in r.getMessage()]
    assert len(warnings) == 1 and "no C++ compiler" in warnings[0].getMessage()


def test_single_states_and_gradients_stay_eager(monkeypatch, fresh_compile_state):
    """Batches of one and steps that need gradients never reach the compiled function."""
    calls = []
    monkeypatch.setattr(
        fused.CompiledAdvance, "call", classmethod(lambda cls, *a, **k: calls.append(1))
    )
    system = chain(2, compile=True)
    x, tau = states(4, 2, seed=31)
    system.step(0, x[0], tau[0])
    system.step(0, x.requires_grad_(True), tau).sum().backward()
    assert not calls and x.grad is not None


def test_compile_flag_reaches_the_dynamics():
    assert SwingUpTask(num_links=2, compile=True).dynamics.compile
    assert not SwingUpTask(num_links=2).dynamics.compile


def test_batched_dual_equals_one_problem_at_a_time():
    """Batching and compaction do not couple the problems: each row is solved on its own."""
    task = SwingUpTask(num_links=2, horizon=12, reward_steps=5)
    policy = LinearGaussianPolicy(horizon=12, state_dim=4, action_dim=2)
    policy.gain.normal_(0, 0.5, generator=torch.Generator().manual_seed(0))
    traj = rollout(task, policy, 300, generator=torch.Generator().manual_seed(1))
    from pireps_torch.algorithms.values import path_values

    values = path_values(traj, 1.0)
    features = state_features(traj.states[:-1])
    batched = solve_dual(values, features, kl_bound=0.9)
    assert not batched.fallback.any() and (batched.iterations.unique().numel() > 1)
    for t in range(task.horizon):
        alone = solve_dual(values[t : t + 1], features[t : t + 1], kl_bound=0.9)
        torch.testing.assert_close(batched.weights[t], alone.weights[0], rtol=1e-9, atol=1e-12)
        assert batched.iterations[t] == alone.iterations[0]


@pytest.mark.parametrize("m", [1, 2, 4, 5])
@pytest.mark.parametrize("batched", [False, True])
def test_log_density_equals_the_multivariate_normal(m, batched):
    """The column-by-column Mahalanobis sum (m <= 4) and the triangular solve (m > 4)."""
    g = torch.Generator().manual_seed(m)
    factor = torch.randn(3, m, m, generator=g, dtype=torch.float64)
    cov = factor @ factor.mT + 0.5 * torch.eye(m, dtype=torch.float64)
    cov = cov if batched else cov[0]
    residual = torch.randn(3, 7, m, generator=g, dtype=torch.float64)
    got = log_density(residual, torch.linalg.cholesky(cov))
    loc = torch.zeros(m, dtype=torch.float64)
    mvn = torch.distributions.MultivariateNormal(loc, cov[:, None] if batched else cov)
    torch.testing.assert_close(got, mvn.log_prob(residual), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("m", [1, 2, 5])
def test_log_density_gradients_equal_the_multivariate_normal(m):
    """The in-place steps on the Mahalanobis temporaries leave autograd intact (MLP fits)."""
    g = torch.Generator().manual_seed(10 + m)
    factor = torch.randn(m, m, generator=g, dtype=torch.float64)
    tril = torch.linalg.cholesky(factor @ factor.T + 0.5 * torch.eye(m, dtype=torch.float64))
    residual = torch.randn(4, 6, m, generator=g, dtype=torch.float64)
    grads = []
    for fn in (
        lambda r, L: log_density(r, L),
        lambda r, L: torch.distributions.MultivariateNormal(
            torch.zeros(m, dtype=r.dtype), scale_tril=L
        ).log_prob(r),
    ):
        r, L = residual.clone().requires_grad_(), tril.clone().requires_grad_()
        fn(r, L).sum().backward()
        grads.append((r.grad, L.grad.tril()))
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("shape", [(70, 800, 2), (4099,), (4096,), (3, 5000), (13,), (2, 7)])
def test_standard_normal_is_torch_randn_to_an_ulp(shape):
    """The fast float64 path draws torch.randn's uniforms and transform; small sizes are randn."""
    ours, theirs = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    got = standard_normal(shape, generator=ours)
    want = torch.randn(shape, generator=theirs, dtype=torch.float64)
    assert got.shape == want.shape and got.dtype == torch.float64
    torch.testing.assert_close(got, want, rtol=4 * torch.finfo(torch.float64).eps, atol=1e-300)
    if math.prod(shape) < 4096:
        assert torch.equal(got, want)
    assert torch.equal(torch.rand(5, generator=ours), torch.rand(5, generator=theirs))  # same state
    single = standard_normal(shape, generator=torch.Generator().manual_seed(7), dtype=torch.float32)
    assert torch.equal(single, torch.randn(shape, generator=torch.Generator().manual_seed(7)))


def test_standard_normal_moments():
    values = standard_normal((1_000_000,), generator=torch.Generator().manual_seed(0))
    assert bool(torch.isfinite(values).all())
    # Mean, variance, skewness and excess kurtosis of N(0, 1), within 5 standard errors.
    moments = [values.mean(), values.var() - 1, (values**3).mean(), (values**4).mean() - 3]
    errors = [1, math.sqrt(2), math.sqrt(15), math.sqrt(96)]
    for moment, error in zip(moments, errors, strict=True):
        assert abs(float(moment)) < 5 * error / 1000


def test_a_diverging_rollout_names_its_first_bad_step():
    task = SwingUpTask(num_links=2, horizon=6, reward_steps=1, torque_limit=1e308)
    policy = LinearGaussianPolicy(horizon=6, state_dim=4, action_dim=2, init_std=1e-3)
    policy.offset[2] = 1e308  # overflows the accelerations at step 2
    with pytest.raises(RolloutDiverged, match="first at step 3 of 6"):
        rollout(task, policy, 4, generator=torch.Generator().manual_seed(0), deterministic=True)


# ------------------------------------------------------------------ torch.compile (pytest -m slow)


@pytest.fixture
def slow_only(request):
    if "slow" not in (request.config.option.markexpr or ""):
        pytest.skip("slow (compiles for about a minute on 2 cores): run with pytest -m slow")


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 4])
def test_compiled_step_equals_eager(n, slow_only):
    eager, compiled = chain(n, torque_limit=10.0), chain(n, torque_limit=10.0, compile=True)
    for num in (3, 500):  # one compile, dynamic in the batch size
        x, tau = states(num, n, seed=40 + num)
        got = compiled.step(0, x, tau)
        assert not fused.CompiledAdvance.failed
        torch.testing.assert_close(got, eager.step(0, x, tau), rtol=1e-12, atol=1e-11)


@pytest.mark.slow
def test_compiled_rollout_follows_the_eager_one(slow_only):
    """Over a whole swing-up rollout the two differ only by chaos-amplified round-off."""
    kw = {"num_links": 2, "horizon": 20, "reward_steps": 5}
    eager, compiled = SwingUpTask(**kw), SwingUpTask(**kw, compile=True)
    policy = LinearGaussianPolicy(horizon=20, state_dim=4, action_dim=2)
    a = rollout(eager, policy, 200, generator=torch.Generator().manual_seed(3))
    b = rollout(compiled, policy, 200, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.controls[0], b.controls[0])
    assert (a.states - b.states).abs().max() < 1e-8
