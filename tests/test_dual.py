"""The PI-REPS dual (docs/algorithm.md §2 step 4): its identities, its form, its numerics."""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import pytest
import torch

from pireps_torch.algorithms.dual import blocks, newton, problem, solve_dual
from pireps_torch.algorithms.dual import objective as dual_objective
from pireps_torch.algorithms.features import quadratic_features, state_features

EPS = 0.9
SOLVERS = ["newton", "lbfgs"]


def _problems(batch=6, n=800, dim=4, scale=1e3, seed=0, residual=0.3):
    """Values that are mostly a quadratic function of x plus a residual, like the swing-up."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, n, dim, generator=g, dtype=torch.float64)
    quad = (x**2).sum(-1) + 0.5 * x[..., 0] * x[..., 1] - x[..., 2]
    noise = torch.randn(batch, n, generator=g, dtype=torch.float64)
    values = -scale * (quad + residual * noise)
    return values, x


def _assert_identities(sol, eps=EPS, tol=1e-6):
    assert torch.isfinite(sol.weights).all()
    assert torch.allclose(
        sol.weights.sum(-1), torch.ones(sol.weights.shape[0], dtype=torch.float64)
    )
    assert not sol.fallback.any()
    assert (sol.feature_error <= tol).all(), sol.feature_error
    active = sol.bound_active
    assert ((sol.kl[active] - eps).abs() <= tol).all(), sol.kl
    assert (sol.kl[~active] <= eps + tol).all()
    assert (sol.eta >= 0).all()


def _feature_residual(sol, features):
    """Independent check of the feature identity: max_j |Σ w φ_j − mean φ_j| / std φ_j."""
    mean = features.mean(dim=1)
    std = features.std(dim=1, correction=0).clamp_min(1e-300)
    return (((sol.weights[:, :, None] * features).sum(1) - mean) / std).abs().amax(-1)


@pytest.mark.parametrize("solver", SOLVERS)
def test_identities_on_random_problems(solver):
    values, x = _problems()
    features = state_features(x)
    sol = solve_dual(values, features, kl_bound=EPS, solver=solver)
    _assert_identities(sol)
    assert sol.bound_active.all()
    assert (_feature_residual(sol, features) < 1e-6).all()
    kl = (sol.weights * torch.log(sol.weights * values.shape[1])).sum(-1)
    assert torch.allclose(kl, torch.full_like(kl, EPS), atol=1e-6)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("scale", [1e-2, 1.0, 1e6, 1e9])
def test_identities_are_scale_free(solver, scale):
    """From |A| ~ 1e-2 (bound inactive: η = 0, KL < ε) to |A| ~ 1e9 with a tiny residual."""
    values, x = _problems(batch=3, scale=scale, residual=1e-3)
    sol = solve_dual(values, state_features(x), kl_bound=EPS, solver=solver)
    _assert_identities(sol)


def test_raw_features_of_order_1e6_are_handled():
    values, x = _problems(batch=3, scale=1e6)
    raw = quadratic_features(x) * 1e6 + 3e6  # unstandardised, large offset
    sol = solve_dual(values, raw, kl_bound=EPS)
    _assert_identities(sol)
    assert (_feature_residual(sol, raw) < 1e-6).all()


def test_quadratic_features_are_the_monomials_and_fill_a_given_buffer():
    x = torch.randn(3, 5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    i, j = torch.triu_indices(4, 4)
    expected = torch.cat([x, x[..., i] * x[..., j]], dim=-1)  # x_i x_j for i <= j, row-major
    assert torch.equal(quadratic_features(x), expected)
    buffer = torch.full((3, 5, 14), float("nan"), dtype=torch.float64)
    assert quadratic_features(x, out=buffer) is buffer and torch.equal(buffer, expected)
    with pytest.raises(ValueError, match=r"out must be a contiguous torch.float64 tensor of shape"):
        quadratic_features(x, out=torch.empty(3, 5, 13, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"got torch.float32 of shape \(3, 5, 14\)"):
        quadratic_features(x, out=torch.empty(3, 5, 14))


def test_weights_have_the_exponential_family_form():
    """log w = (A − θᵀφ)/(η+1) + c: after removing A/(η+1), log w is affine in φ."""
    values, x = _problems(batch=4, scale=1e3)
    features = state_features(x)
    sol = solve_dual(values, features, kl_bound=EPS)
    target = sol.weights.log() - values / (1.0 + sol.eta[:, None])
    design = torch.cat([torch.ones_like(features[..., :1]), features], dim=-1)
    coef = torch.linalg.lstsq(design, target[..., None]).solution
    residual = target - (design @ coef).squeeze(-1)
    assert residual.abs().max() < 1e-8 * (1 + target.abs().max())


def test_ties_and_constant_features():
    values, x = _problems(batch=2, n=400)
    values = torch.round(values * 2) / 2  # many tied values
    features = state_features(x)
    features[..., 3] = 0.0  # a constant (dropped) feature
    sol = solve_dual(values, features, kl_bound=EPS)
    _assert_identities(sol)


def test_nearly_collinear_features_are_matched_not_dropped():
    # Two features whose correlation matrix has a relative eigenvalue of about 1e-11 (std
    # 3e-6 of a standardised feature in their difference), and values that depend on that
    # difference: the direction is real, so the weights must match it to the check's 1e-6
    # (a whitening that dropped it left errors near 1e-5 and took the fallback).
    g = torch.Generator().manual_seed(3)
    x = torch.randn(4, 2000, 2, generator=g, dtype=torch.float64)
    delta = 4.5e-6
    features = torch.stack([x[..., 0], x[..., 0] + delta * x[..., 1], x[..., 1] ** 2], dim=-1)
    values = -1e3 * (x[..., 1] + 0.3 * x[..., 0] ** 2)
    centred = features - features.mean(1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred / centred.shape[1]
    std = cov.diagonal(dim1=1, dim2=2).sqrt()
    evals = torch.linalg.eigvalsh(cov / (std[:, :, None] * std[:, None, :]))
    assert ((evals[:, 0] / evals[:, -1]) < 1e-10).all()
    assert ((evals[:, 0] / evals[:, -1]) > 1e-12).all()
    sol = solve_dual(values, features, kl_bound=EPS)
    _assert_identities(sol)


def test_fewer_samples_than_features():
    values, x = _problems(batch=3, n=8)
    features = state_features(x)  # 14 features, 8 samples
    sol = solve_dual(values, features, kl_bound=0.5)
    assert torch.isfinite(sol.weights).all()
    assert (_feature_residual(sol, features) < 1e-6).all()
    assert (sol.kl <= 0.5 + 1e-6).all()


def test_all_values_equal_gives_uniform_weights():
    values = torch.full((2, 50), -3.0e6, dtype=torch.float64)
    x = torch.randn(2, 50, 3, dtype=torch.float64)
    sol = solve_dual(values, state_features(x), kl_bound=EPS)
    assert torch.allclose(sol.weights, torch.full_like(sol.weights, 1 / 50))
    assert not sol.fallback.any() and (sol.eta == 0).all()


def test_small_values_leave_the_bound_inactive():
    """With temperature η+1 ≥ 1, values spread much less than 1 cannot reach KL = ε."""
    values, x = _problems(batch=2, scale=1e-2)
    sol = solve_dual(values, state_features(x), kl_bound=EPS)
    _assert_identities(sol)
    assert not sol.bound_active.any() and (sol.eta == 0).all() and (sol.kl < EPS).all()


def test_inactive_bound_when_features_explain_the_values():
    """A exactly quadratic in x: θ absorbs it all, weights are uniform, η = 0, KL = 0 ≤ ε."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 300, 2, generator=g, dtype=torch.float64)
    features = state_features(x)
    values = -1e6 * (features @ torch.tensor([1.0, -2.0, 0.5, 0.3, 1.5], dtype=torch.float64))
    sol = solve_dual(values, features, kl_bound=EPS)
    assert not sol.fallback.any()
    assert (sol.eta == 0).all() and (sol.kl < 1e-8).all()


def test_no_features_variant_meets_the_bound_exactly():
    values, _ = _problems(batch=5, scale=1e6)
    sol = solve_dual(values, None, kl_bound=EPS)
    assert ((sol.kl - EPS).abs() < 1e-9).all()
    expected = torch.softmax(values / (1 + sol.eta[:, None]), dim=-1)
    assert torch.allclose(sol.weights, expected, rtol=1e-6, atol=1e-12)


def test_failed_solve_falls_back_and_is_counted():
    values, x = _problems(batch=3)
    sol = solve_dual(values, state_features(x), kl_bound=EPS, max_iterations=1)
    assert sol.fallback.all()
    assert torch.isfinite(sol.weights).all()
    assert ((sol.kl - EPS).abs() < 1e-9).all()  # the fallback meets the KL bound exactly


def test_non_finite_values_are_refused():
    values, x = _problems(batch=2)
    values[1, 5] = float("nan")
    with pytest.raises(ValueError, match="NaN or Inf in problems \\[1\\]"):
        solve_dual(values, state_features(x), kl_bound=EPS)


def test_the_finite_check_names_exactly_the_bad_problems():
    """Inf features in one problem; in another, finite values whose row sum overflows (the
    cheap sum test flags it, the exact check clears it)."""
    values, x = _problems(batch=3)
    features = state_features(x)
    features[2, 7, 0] = float("-inf")
    with pytest.raises(ValueError, match="features contain NaN or Inf in problems \\[2\\]"):
        solve_dual(values, features, kl_bound=EPS)
    huge = torch.full((3, 4), 1e308, dtype=torch.float64)
    assert problem.all_finite(huge).all() and not torch.isfinite(huge.sum(-1)).any()
    huge[1, 2] = float("inf")
    assert problem.all_finite(huge).tolist() == [True, False, True]


def test_bad_arguments():
    values, x = _problems(batch=1)
    with pytest.raises(ValueError, match="kl_bound"):
        solve_dual(values, state_features(x), kl_bound=0.0)
    with pytest.raises(ValueError, match="solver"):
        solve_dual(values, state_features(x), kl_bound=EPS, solver="adam")
    with pytest.raises(ValueError, match="features must have shape"):
        solve_dual(values, state_features(x)[:, :10], kl_bound=EPS)


def test_closed_form_derivatives_match_autograd():
    """The Newton solver's gradient and Hessian in (u, β), u = ν θ̃, against autograd."""
    values, x = _problems(batch=2, n=200)
    p = problem.prepare(values, state_features(x), EPS)
    k = p.phi.shape[-1]
    u = 0.1 * torch.randn(2, k, dtype=torch.float64)
    beta = torch.tensor([-0.7, 0.4], dtype=torch.float64)
    grad, hess, _, _ = dual_objective.derivatives(p, u, beta)
    for b in range(2):
        sub = problem.Problem(
            p.abar[b : b + 1],
            p.scale[b : b + 1],
            p.phi[b : b + 1],
            p.centred[b : b + 1],
            p.feature_std[b : b + 1],
            EPS,
        )

        def objective(v, sub=sub):
            nu = dual_objective.temperature(1.0 / sub.scale, v[k:])
            return dual_objective.objective(sub, v[None, :k] / nu, v[k:]).sum()

        v = torch.cat([u[b], beta[b : b + 1]])
        auto_grad = torch.autograd.functional.jacobian(objective, v)
        auto_hess = torch.autograd.functional.hessian(objective, v)
        assert torch.allclose(grad[b], auto_grad, atol=1e-12, rtol=1e-9)
        assert torch.allclose(hess[b], auto_hess, atol=1e-12, rtol=1e-9)


def test_convex_hessian_drops_only_the_negative_beta_curvature():
    """Far from the solution (KL > ε) the convexified Hessian is positive semi-definite and
    differs from the exact one only in ∂²G/∂β², by the term e^β (ε − KL)."""
    values, x = _problems(batch=3, n=200)
    p = problem.prepare(values, state_features(x), EPS)
    k = p.phi.shape[-1]
    u = torch.zeros(3, k, dtype=torch.float64)
    beta = torch.tensor([-3.0, -2.0, -1.0], dtype=torch.float64)
    _, exact, _, kl = dual_objective.derivatives(p, u, beta)
    _, convex, _, _ = dual_objective.derivatives(p, u, beta, convex=True)
    assert bool((kl > EPS).all())  # cold: the weights are more concentrated than ε allows
    difference = convex - exact
    assert torch.allclose(difference[:, k, k], beta.exp() * (kl - EPS), rtol=1e-12)
    difference[:, k, k] = 0
    assert bool((difference == 0).all())
    assert bool((torch.linalg.eigvalsh(convex) > -1e-12).all())


def test_dual_value_matches_the_paper_form_at_the_optimum():
    """At the solution, g(θ, η) of §2 equals the scale-free objective mapped back."""
    values, x = _problems(batch=1, n=300, scale=10.0)
    features = state_features(x)
    sol = solve_dual(values, features, kl_bound=EPS)
    v = 1 + sol.eta
    # Recover θ from the weights: log w − A/v = −θᵀφ/v + c.
    target = sol.weights.log() - values / v[:, None]
    design = torch.cat([torch.ones_like(features[..., :1]), features], dim=-1)
    coef = torch.linalg.lstsq(design, target[..., None]).solution.squeeze(-1)
    theta = -coef[:, 1:] * v[:, None]
    z = (values - (features @ theta[..., None]).squeeze(-1)) / v[:, None]
    g = v * (torch.logsumexp(z, -1) - math.log(z.shape[-1])) + sol.eta * EPS  # φ̂ = 0
    # g is minimal: moving η either way increases it (θ fixed at its optimum is not needed
    # for this one-sided check because ∂g/∂η = ε − KL = 0 there).
    for dv in (1e-3, -1e-3):
        v2 = v + dv
        z2 = (values - (features @ theta[..., None]).squeeze(-1)) / v2[:, None]
        g2 = v2 * (torch.logsumexp(z2, -1) - math.log(z2.shape[-1])) + (v2 - 1) * EPS
        assert (g2 >= g - 1e-9 * g.abs()).all()


def test_large_n_starts_from_a_subsample_and_reaches_the_cold_solution(monkeypatch):
    # From blocks.SUBSAMPLE_FROM samples on, Newton starts from each problem's solution on a
    # strided subset; the result must be the same optimum as the cold start, within a few
    # full-size iterations (these synthetic problems are easy: the cold start takes about
    # as few). Eight problems make two blocks of six and two, each warm-started
    # from its own subset solve.
    assert blocks.GROUP_ELEMENTS // 40_000 == 6
    values, x = _problems(batch=8, n=40_000, dim=3)
    features = quadratic_features(x)
    warm = solve_dual(values, features, kl_bound=EPS)
    _assert_identities(warm)
    assert _feature_residual(warm, features).max() <= 1e-6
    monkeypatch.setattr(blocks, "SUBSAMPLE_FROM", 10**9)  # the cold path
    cold = solve_dual(values, features, kl_bound=EPS)
    _assert_identities(cold)
    torch.testing.assert_close(warm.weights, cold.weights, rtol=1e-5, atol=1e-12)
    torch.testing.assert_close(warm.eta, cold.eta, rtol=1e-5, atol=0)
    assert int(warm.iterations.max()) <= 4


def test_the_weights_do_not_depend_on_the_features_affine_units():
    # PI-REPS passes the raw quadratic features: the standardised ones (state_features)
    # and any invertible affine map of them per problem give the same weights, because
    # E_w φ = φ̂ is the same constraint for Aφ + b.
    values, x = _problems(batch=4, dim=3)
    raw = quadratic_features(x)
    g = torch.Generator().manual_seed(5)
    d = raw.shape[-1]
    mix = torch.eye(d, dtype=torch.float64) + 0.3 * torch.randn(
        4, d, d, generator=g, dtype=torch.float64
    )
    shift = 1e3 * torch.randn(4, 1, d, generator=g, dtype=torch.float64)
    reference = solve_dual(values, state_features(x), kl_bound=EPS)
    for features in (raw, raw @ mix.mT + shift):
        sol = solve_dual(values, features, kl_bound=EPS)
        _assert_identities(sol)
        torch.testing.assert_close(sol.weights, reference.weights, rtol=0, atol=1e-9)
        torch.testing.assert_close(sol.eta, reference.eta, rtol=1e-7, atol=0)


def test_after_a_rejected_step_the_next_is_at_most_half_as_long():
    # Problem 0 rejected a step of length 2 and its fresh step has length 4: the fresh
    # step, cut to length 1. Problem 1 rejected a step of length 2 whose fresh successor
    # is already short (0.5): as it is. Problem 2 accepted, problem 3 is done: their fresh
    # steps, bit for bit.
    f64 = {"dtype": torch.float64}
    accept = torch.tensor([False, False, True, False])
    done = torch.tensor([False, False, False, True])
    theta, beta = torch.ones(4, 1, **f64), torch.zeros(4, **f64)
    trial = (torch.ones(4, 1, **f64), torch.full((4,), 2.0, **f64))  # rejected: Δβ = 2
    fresh_theta = torch.tensor([[1.0], [1.3], [7.0], [7.0]], **f64)
    fresh_beta = torch.tensor([-4.0, 0.4, 3.0, 3.0], **f64)
    got_theta, got_beta = newton._backtrack(
        accept, done, trial, theta, beta, fresh_theta, fresh_beta
    )
    assert newton.BACKTRACK == 0.5
    assert got_theta.tolist() == [[1.0], [1.3], [7.0], [7.0]]
    assert got_beta.tolist() == [-1.0, 0.4, 3.0, 3.0]
    everything = torch.ones(4, dtype=torch.bool)  # nothing rejected: the fresh steps
    same = newton._backtrack(everything, done, trial, theta, beta, fresh_theta, fresh_beta)
    assert same[0] is fresh_theta and same[1] is fresh_beta


def test_a_step_whose_first_direction_stays_rejected_is_solved():
    # One step dual of a seeded default run (iteration 132, N = 1600): its first Newton
    # direction from the cold start is rejected at every length down to 1e-7, so halving
    # along it alone stalled and the problem took the θ = 0 fallback; the fresh steps of
    # the raised damping, halved in length, reach the optimum.
    data = torch.load(Path(__file__).parent / "data" / "dual_stall_step.pt", weights_only=True)
    sol = solve_dual(data["values"], data["features"], kl_bound=data["kl_bound"])
    _assert_identities(sol, eps=data["kl_bound"], tol=1e-8)
    assert int(sol.iterations.max()) <= 40


def test_backtracking_reaches_the_damped_solvers_optimum_in_fewer_iterations(monkeypatch):
    # Cauchy-tailed values put the weight on a few samples, where full Newton steps are
    # rejected: cutting the next step to half the rejected one's length reaches the same
    # optimum as raising the damping alone, in fewer iterations on these problems.
    g = torch.Generator().manual_seed(0)
    x = torch.randn(8, 800, 4, generator=g, dtype=torch.float64)
    u = torch.rand(8, 800, generator=g, dtype=torch.float64)
    values = -(x**2).sum(-1) + torch.tan(math.pi * (u - 0.5))
    features = quadratic_features(x)
    halved = solve_dual(values, features, kl_bound=EPS)
    monkeypatch.setattr(newton, "_backtrack", lambda *args: args[-2:])  # the fresh step
    damped = solve_dual(values, features, kl_bound=EPS)
    for sol in (halved, damped):
        _assert_identities(sol, tol=1e-7)
    torch.testing.assert_close(halved.weights, damped.weights, rtol=0, atol=1e-8)
    torch.testing.assert_close(halved.eta, damped.eta, rtol=1e-7, atol=0)
    assert int(halved.iterations.sum()) < int(damped.iterations.sum())


def test_overwrite_features_centres_in_place_and_changes_nothing_else():
    values, x = _problems(batch=4, n=300, dim=3)
    features = quadratic_features(x)
    kept = features.clone()
    plain = solve_dual(values, features, kl_bound=EPS)
    assert torch.equal(features, kept)  # by default the input is left alone
    own = solve_dual(values, features, kl_bound=EPS, overwrite_features=True)
    for name in ("weights", "eta", "kl", "feature_error", "iterations"):
        assert torch.equal(getattr(own, name), getattr(plain, name)), name
    torch.testing.assert_close(features, kept - kept.mean(dim=-2, keepdim=True), rtol=0, atol=0)


def test_blocks_of_problems_give_the_one_block_solution(monkeypatch, caplog):
    """solve_dual prepares and solves ~blocks.GROUP_ELEMENTS values at a time; the blocks are
    independent problems, so splitting them changes nothing, and a failure is reported
    once for the whole batch."""
    values, x = _problems(batch=5)
    features = state_features(x)
    whole = solve_dual(values, features, kl_bound=EPS)
    monkeypatch.setattr(blocks, "GROUP_ELEMENTS", 2 * values.shape[1])  # blocks 2, 2, 1
    split = solve_dual(values, features, kl_bound=EPS)
    for name in ("weights", "eta", "kl", "feature_error", "log_temperature"):
        torch.testing.assert_close(
            getattr(split, name), getattr(whole, name), rtol=1e-12, atol=1e-15
        )
    assert torch.equal(split.iterations, whole.iterations)
    with caplog.at_level("WARNING", logger="pireps_torch.algorithms.dual"):
        failed = solve_dual(values, features, kl_bound=EPS, max_iterations=1)
    assert failed.fallback.all()
    assert [r.getMessage() for r in caplog.records] == [
        "dual: 5 of 5 problems failed the identity check; using the θ = 0 fallback"
    ]


def test_the_weights_ignore_the_order_with_large_offsets():
    """Values at −1e12 that differ by 1e-3, and a feature at −1e13 that explains them up to
    its rounding: the computed means carry order-dependent ulps of the offsets, which the
    centring and the residual must not pass on to the weights."""
    g = torch.Generator().manual_seed(3)
    values = -1e12 + 1e-3 * torch.randn(1, 5, generator=g, dtype=torch.float64)
    features = torch.stack(
        [10 * torch.randn(1, 5, generator=g, dtype=torch.float64), 10 * values], -1
    )
    sol = solve_dual(values, features, kl_bound=1.0)
    for seed in range(20):
        perm = torch.randperm(5, generator=torch.Generator().manual_seed(seed))
        permuted = solve_dual(values[:, perm], features[:, perm], kl_bound=1.0)
        assert torch.equal(sol.fallback, permuted.fallback)
        assert (sol.weights[:, perm] - permuted.weights).abs().sum() < 1e-9
    # The feature identity in exact rational arithmetic, in units of the feature's std.
    w = [Fraction(x) for x in sol.weights[0].tolist()]
    for j in range(2):
        column = [Fraction(x) for x in features[0, :, j].tolist()]
        mean = sum(column) / len(column)
        std = math.sqrt(float(sum((x - mean) ** 2 for x in column) / len(column)))
        assert (
            abs(float(sum(wi * (x - mean) for wi, x in zip(w, column, strict=True)))) < 1e-6 * std
        )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kl_bound": math.inf}, "kl_bound must be a finite number > 0, got inf"),
        ({"kl_bound": math.nan}, "kl_bound must be a finite number > 0, got nan"),
        ({"kl_bound": 0.0}, "kl_bound must be a finite number > 0, got 0.0"),
        ({"kl_bound": True}, "kl_bound must be a finite number > 0, got True"),
        ({"max_iterations": -1}, "max_iterations must be an integer >= 1, got -1"),
        ({"max_iterations": 0}, "max_iterations must be an integer >= 1, got 0"),
        ({"max_iterations": 10.0}, "max_iterations must be an integer >= 1, got 10.0"),
        ({"tolerance": math.nan}, "tolerance must be a finite number > 0, got nan"),
        ({"tolerance": -1e-8}, "tolerance must be a finite number > 0, got -1e-08"),
        ({"check_tolerance": math.inf}, "check_tolerance must be a finite number > 0, got inf"),
        ({"check_tolerance": math.nan}, "check_tolerance must be a finite number > 0, got nan"),
        ({"solver": "adam"}, "solver must be one of 'newton', 'lbfgs'; got 'adam'"),
        ({"overwrite_features": 1}, "overwrite_features must be true or false, got 1"),
    ],
)
def test_bad_arguments_are_refused_by_name(kwargs, message):
    values, x = _problems(batch=1, n=20)
    arguments = {"kl_bound": EPS, **kwargs}
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        solve_dual(values, state_features(x), **arguments)


@pytest.mark.parametrize(
    ("values", "features", "message"),
    [
        ([[1.0, 2.0]], None, "values must be a torch.Tensor, got list"),
        (torch.ones(1, 3, dtype=torch.complex128), None, "values must be a real tensor"),
        (torch.ones(1, 3), torch.ones(1, 3, 1, dtype=torch.bool), "features must be a real tensor"),
    ],
)
def test_inputs_that_are_not_real_tensors_are_refused(values, features, message):
    with pytest.raises(TypeError, match=message):
        solve_dual(values, features, kl_bound=EPS)


HUGE = torch.finfo(torch.float64).max


@pytest.mark.parametrize(
    ("value_scale", "value_offset", "feature_scale"),
    [
        (1e300, 0.0, 1.0),  # (A − mean A)² overflows
        (0.2 * HUGE, 0.5 * HUGE, 1.0),  # A − mean A itself overflows
        (1.0, 0.0, 1e300),  # φφᵀ overflows
        (1.0, 0.0, 0.3 * HUGE),  # Σ φ overflows
        (1.0, 0.0, 1e-300),  # φφᵀ underflows: the features must not vanish
        (1e300, 0.0, 1e300),
    ],
)
def test_values_and_features_of_extreme_magnitude(value_scale, value_offset, feature_scale):
    """The same weights as the problem at unit scale (the dual is invariant to the units of
    φ, and at |A| ≫ 1 to the units of A up to η + 1 ≈ η), finite, both identities met."""
    values, x = _problems(batch=2, n=200, scale=1.0)
    values, features = values / values.abs().max(), x / x.abs().max()  # |A|, |φ| ≤ 1
    reference = solve_dual(values, features, kl_bound=EPS)
    sol = solve_dual(value_offset + value_scale * values, feature_scale * features, kl_bound=EPS)
    _assert_identities(sol)
    assert torch.isfinite(sol.eta).all() and torch.isfinite(sol.log_temperature).all()
    if value_scale == 1.0:
        assert torch.allclose(sol.weights, reference.weights, rtol=1e-6, atol=1e-12)
