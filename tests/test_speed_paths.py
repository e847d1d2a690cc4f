"""The fast paths compute what the plain ones do (docs/performance.md): the column form of the
dynamics against the batched LU solve, torch.compile against eager (slow: ``pytest -m slow``),
the compile fallback, and the batched, compacted dual against one problem at a time."""

from __future__ import annotations

import logging
import math
import sys

import pytest
import torch

from pireps_torch import threads
from pireps_torch.algorithms import PIREPS
from pireps_torch.algorithms.dual import Workspace, blocks, objective, solve_dual
from pireps_torch.algorithms.features import state_features
from pireps_torch.dynamics import NLinkPendulum, fused, nlink
from pireps_torch.gaussian import log_density, standard_normal
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import RolloutDiverged, rollout
from pireps_torch.tasks import SwingUpTask

rollout_module = sys.modules["pireps_torch.rollout"]  # the package exports the function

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


@pytest.mark.parametrize("num", [1, 7, 800, 1001])
def test_double_link_rows_equal_the_column_form_bit_for_bit(num):
    """The in-place row loop of the double link performs the column form's arithmetic."""
    system = chain(2, torque_limit=10.0)
    x, tau = states(num, 2, seed=50 + num)
    want = fused.advance(
        x,
        tau,
        system._coefficients,
        integrator="semi_implicit_euler",
        substeps=10,
        h=system.dt / 10,
    )
    got = fused.two_link_semi_implicit_rows(
        x, tau, system._row_constants, substeps=10, h=system.dt / 10
    )
    assert torch.equal(got, want)
    assert torch.equal(
        system.step(0, x, tau),
        fused.advance(
            x,
            system.saturate(tau),
            system._coefficients,
            integrator="semi_implicit_euler",
            substeps=10,
            h=system.dt / 10,
        ),
    )


def test_double_link_rows_keep_gradients_on_the_column_form():
    system = chain(2)
    x, tau = states(5, 2, seed=60)
    x.requires_grad_(True)
    system.step(0, x, tau).sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())


@pytest.mark.parametrize("deterministic", [False, True])
def test_rollout_on_rows_equals_the_column_form_bit_for_bit(monkeypatch, deterministic):
    """The whole rollout (dynamics, cached exploration factor, noise scaled in one op) gives
    the numbers of the plain per-step program: the column form, Σ_t factored at every step,
    the noise scaled by a matrix product at every step."""
    task = SwingUpTask(num_links=2, horizon=15, reward_steps=5)
    policy = LinearGaussianPolicy.for_task(task, init_std=2.0)
    policy.gain.normal_(0, 0.3, generator=torch.Generator().manual_seed(4))
    fast = rollout(
        task, policy, 200, generator=torch.Generator().manual_seed(2), deterministic=deterministic
    )
    monkeypatch.setattr(task.dynamics, "_row_constants", None)
    monkeypatch.setattr(
        type(policy), "exploration_tril", lambda self: torch.linalg.cholesky(self.cov)
    )
    monkeypatch.setattr(rollout_module, "_diagonal", lambda matrix: None)  # L taken as full
    plain = rollout(
        task, policy, 200, generator=torch.Generator().manual_seed(2), deterministic=deterministic
    )
    monkeypatch.undo()
    for name in ("states", "commands", "noise", "controls", "rewards", "log_ratio"):
        assert torch.equal(getattr(fast, name), getattr(plain, name)), name


def test_a_full_noise_factor_is_applied_step_by_step():
    """A correlated Σ_ε takes the per-step product: the noise has covariance Σ_ε."""
    task = SwingUpTask(num_links=2, horizon=3, reward_steps=1)
    task.noise_cov = torch.tensor([[4.0, 1.5], [1.5, 2.0]], dtype=torch.float64)
    policy = LinearGaussianPolicy.for_task(task)
    traj = rollout(task, policy, 20_000, generator=torch.Generator().manual_seed(0))
    cov = torch.cov(traj.noise.reshape(-1, 2).T)
    torch.testing.assert_close(cov, task.noise_cov, rtol=0.03, atol=0.03)


def test_the_exploration_factor_follows_every_change_of_the_covariance():
    policy = LinearGaussianPolicy(horizon=4, state_dim=4, action_dim=2, init_std=1.5)
    first = policy.exploration_tril()
    assert first is policy.exploration_tril()  # cached while Σ stays
    torch.testing.assert_close(first, torch.linalg.cholesky(policy.cov))
    policy.cov[2] = torch.tensor([[4.0, 1.0], [1.0, 3.0]], dtype=torch.float64)  # in place
    torch.testing.assert_close(policy.exploration_tril(), torch.linalg.cholesky(policy.cov))
    policy.fit_exploration(
        torch.eye(2, dtype=torch.float64).expand(4, 2, 2) * 9.0, torch.eye(2, dtype=torch.float64)
    )
    torch.testing.assert_close(policy.exploration_tril(), torch.linalg.cholesky(policy.cov))
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    state["cov"] = torch.eye(2, dtype=torch.float64).expand(4, 2, 2) * 0.25
    policy.load_state_dict(state)
    torch.testing.assert_close(
        policy.exploration_tril(), 0.5 * torch.eye(2, dtype=torch.float64).expand(4, 2, 2)
    )
    moved = policy.to(torch.float32)
    assert moved.exploration_tril().dtype == torch.float32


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


@pytest.mark.parametrize("num", [objective.TILE_SAMPLES, objective.TILE_SAMPLES + 1, 10_000])
def test_tiled_gram_equals_the_one_product(num):
    """Above TILE_SAMPLES samples `moments` sums the Gram matrix in tiles (problems × samples,
    the last tiles partial): the same matrix as one weighted product, to rounding; up to
    TILE_SAMPLES it is that product, bit for bit. The buffers it is given are only reused."""
    g = torch.Generator().manual_seed(num)
    batch, width = 7, 6  # 7 problems: tiles of problems with a partial last one
    columns = torch.randn(batch, width, num, generator=g, dtype=torch.float64)
    z = 3 * torch.randn(batch, num, generator=g, dtype=torch.float64)
    top, gram = objective.moments(columns, z)
    weighted = columns * torch.exp(z - z.amax(dim=-1, keepdim=True))[:, None, :]
    expected = weighted @ columns.transpose(-1, -2)
    assert torch.equal(top, z.amax(dim=-1))
    if num <= objective.TILE_SAMPLES:
        assert torch.equal(gram, expected)
    else:
        torch.testing.assert_close(
            gram, expected, rtol=1e-12, atol=1e-12 * float(expected.abs().max())
        )
    shape = objective.tile_shape(batch, width, num)
    assert shape[0] <= batch and shape[2] == min(num, objective.TILE_SAMPLES)
    buffered = objective.moments(
        columns,
        z,
        out=torch.full(shape, math.nan, dtype=torch.float64),
        exp_out=torch.full((batch + 2, num), math.nan, dtype=torch.float64),
    )
    assert torch.equal(buffered[0], top) and torch.equal(buffered[1], gram)
    # the logits computed by `moments` into a buffer it is given (one row more than needed)
    coef = objective.logit_coefficients(
        torch.ones(batch, 1, dtype=torch.float64), torch.full((batch,), 2.0, dtype=torch.float64)
    )
    logits = (coef[:, None, :] @ columns[:, :3]).squeeze(-2)
    into = torch.full((batch + 1, num), math.nan, dtype=torch.float64)
    from_coef = objective.moments(columns[:, :3], into, coefficients=coef)
    assert torch.equal(into[:batch], logits)
    from_logits = objective.moments(columns[:, :3], logits)
    assert torch.equal(from_coef[0], from_logits[0]) and torch.equal(from_coef[1], from_logits[1])


@pytest.mark.parametrize("count", [1, 2, 3])
def test_helper_threads_change_no_bit_of_the_gram_matrix_or_the_weights(monkeypatch, count):
    """With helper threads `moments` splits its products by problem (`threads.split_batch`),
    in tiles of samples above TILE_SAMPLES: every problem's Gram matrix, and so every weight
    and iteration count of `solve_dual`, is the same bits as on the caller's thread alone."""
    monkeypatch.setattr(threads, "MIN_SPLIT_VALUES", 0)  # split even the small products
    used: set[int] = set()  # the shares that ran

    def spy(fn, *args, **kwargs):
        def recorded(rows, share):
            used.add(share)
            fn(rows, share)

        threads.split_batch(recorded, *args, **kwargs)

    monkeypatch.setattr(objective, "split_batch", spy)
    g = torch.Generator().manual_seed(count)
    tiled = objective.TILE_SAMPLES + 905  # tiles of samples, the last one partial
    try:
        # shares of 1 problem would round differently beside 2+ intra-op threads: none is made
        shapes = [(70, 16, 800), (7, 16, 801), (3, 29, 2000), (2, 16, 800), (1, 4, 50)]
        # tiles of 3 problems (TILE_VALUES // (17 · TILE_SAMPLES)), the last one partial
        shapes += [(10, 17, tiled), (2, 17, tiled)]
        for batch, width, num in shapes:
            columns = torch.randn(batch, width, num, generator=g, dtype=torch.float64)
            z = 3 * torch.randn(batch, num, generator=g, dtype=torch.float64)
            coef = torch.randn(batch, width, generator=g, dtype=torch.float64)
            threads.set_helper_threads(0)
            alone = objective.moments(columns, z)
            logits = (coef[:, None, :] @ columns).squeeze(-2)  # z = c·d, as `moments` fills them
            alone_logits = objective.moments(columns, logits)
            threads.set_helper_threads(count)
            # above TILE_SAMPLES a tile for each thread (one tile: no split)
            for shares in (1, count + 1):
                out = torch.full(
                    objective.tile_shape(batch, width, num, shares), math.nan, dtype=torch.float64
                )
                used.clear()
                split = objective.moments(columns, z, out=out)
                assert torch.equal(split[0], alone[0]) and torch.equal(split[1], alone[1])
                # the logits computed in the shares, into a buffer: the same bits again
                buffer = torch.full((batch + 1, num), math.nan, dtype=torch.float64)
                fused = objective.moments(columns, buffer, out=out, coefficients=coef)
                assert torch.equal(buffer[:batch], logits)
                assert torch.equal(fused[0], alone_logits[0])
                assert torch.equal(fused[1], alone_logits[1])
                tiles = out.shape[0] // objective.tile_shape(batch, width, num)[0]
                groups = -(-batch // objective.tile_shape(batch, width, num)[0])
                # every thread took a share where there were enough problems and tiles
                expected = min(count + 1, batch // 2 if num <= objective.TILE_SAMPLES else groups)
                if num > objective.TILE_SAMPLES:
                    expected = min(expected, tiles)
                assert used == set(range(max(expected, 1)))
        values = torch.randn(9, 700, generator=g, dtype=torch.float64)
        features = torch.randn(9, 700, 3, generator=g, dtype=torch.float64)
        values += 2 * features[..., 0] - features[..., 1] ** 2
        threads.set_helper_threads(0)
        alone = solve_dual(values, features, kl_bound=0.5)
        threads.set_helper_threads(count)
        used.clear()
        split = solve_dual(values, features, kl_bound=0.5)
        assert used == set(range(count + 1))  # the Newton iterations' products were split
    finally:
        threads.set_helper_threads(0)
    assert torch.equal(split.weights, alone.weights)
    assert torch.equal(split.iterations, alone.iterations)


def test_a_kept_workspace_reuses_its_memory_and_changes_no_result():
    """`solve_dual` with a workspace kept across calls (as PIREPS keeps one) gives the
    weights of a call without one (bit for bit; in blocks, to rounding); the buffers are reused
    for requests that fit and replaced by larger ones for those that do not."""
    space = Workspace()
    like = torch.zeros(1, dtype=torch.float64)
    first = space.empty("rows", (3, 4), like)
    again = space.empty("rows", (2, 5), like)
    assert again.data_ptr() == first.data_ptr() and again.is_contiguous()
    larger = space.empty("rows", (5, 5), like)
    assert (
        larger.shape == (5, 5) and space.empty("rows", (4, 6), like).data_ptr() == larger.data_ptr()
    )
    assert space.empty("rows", (2,), torch.zeros(1, dtype=torch.float32)).dtype == torch.float32

    g = torch.Generator().manual_seed(5)
    values = torch.randn(6, 900, generator=g, dtype=torch.float64)
    features = torch.randn(6, 900, 3, generator=g, dtype=torch.float64)
    values += 2 * features[..., 0] - features[..., 1] ** 2
    plain = solve_dual(values, features, kl_bound=0.5)
    kept = Workspace()
    for _ in range(2):  # the second call reuses the first one's buffers
        again = solve_dual(values, features, kl_bound=0.5, workspace=kept)
        assert torch.equal(again.weights, plain.weights)
    saved = blocks.GROUP_ELEMENTS
    blocks.GROUP_ELEMENTS = 2 * 900  # blocks of 2 problems, one workspace for all
    try:
        in_blocks = solve_dual(values, features, kl_bound=0.5, workspace=kept)
    finally:
        blocks.GROUP_ELEMENTS = saved
    torch.testing.assert_close(in_blocks.weights, plain.weights, rtol=1e-12, atol=1e-15)


def test_pireps_keeps_the_features_in_its_workspace_with_the_same_weights():
    """PIREPS writes the dual's features into its workspace: a second call reuses the first
    call's buffer, and both give a fresh PIREPS's weights, bit for bit."""
    task = SwingUpTask(num_links=2)
    policy = LinearGaussianPolicy.for_task(task)
    batch = rollout(task, policy, 64, generator=torch.Generator().manual_seed(2))
    kept, fresh = PIREPS(num_samples=64), PIREPS(num_samples=64)
    first, state = kept.weights(batch, 1.0, kept.init_state())
    buffer = kept._dual_workspace._buffers["features"]
    assert buffer.numel() == task.horizon * 64 * 14  # the quadratic features of the 4 states
    second, _ = kept.weights(batch, 1.0, state)
    assert kept._dual_workspace._buffers["features"].data_ptr() == buffer.data_ptr()
    reference, _ = fresh.weights(batch, 1.0, fresh.init_state())
    assert torch.equal(second.weights, reference.weights)
    assert torch.equal(first.weights, reference.weights)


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


def test_standard_normal_is_torch_randn():
    """Every normal of the library is torch.randn's: the same values and the same stream."""
    for shape, dtype in (
        ((70, 800, 2), torch.float64),
        ((13,), torch.float64),
        ((7,), torch.float32),
    ):
        ours, theirs = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
        got = standard_normal(shape, generator=ours, dtype=dtype)
        assert torch.equal(got, torch.randn(shape, generator=theirs, dtype=dtype))
        assert torch.equal(torch.rand(5, generator=ours), torch.rand(5, generator=theirs))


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
