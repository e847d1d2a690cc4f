"""Property-based tests of the dual (docs/algorithm.md §2 step 4): whatever the input, the weights
are a finite probability vector within the KL bound.

Hypothesis draws random, degenerate (ties, constant values, constant or duplicated
features, fewer samples than features, one outlier) and badly scaled (|A| from 1e-12 to 1e12,
offsets up to 1e12, features from 1e-8 to 1e8) problems. How many examples, and whether they are random, is the Hypothesis
profile's (tests/conftest.py): by default derandomised, so a failure reproduces on every run;
``HYPOTHESIS_PROFILE=wide`` searches 20 times as many random examples.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pireps_torch.algorithms.dual import solve_dual

VALUE_KINDS = ("random", "quadratic", "ties", "constant", "outlier", "two_levels")
FEATURE_KINDS = (
    "none",
    "random",
    "constant_column",
    "duplicated_columns",
    "explains_values",
    "wide",
)


# Tiny problems run fastest on one thread (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_math_thread")


def examples(n: int) -> settings:
    """n examples under the default profile, scaled with the profile's max_examples (100)."""
    return settings(max_examples=max(1, n * settings.default.max_examples // 100))


@st.composite
def dual_problems(draw):
    """(values (B, N), features (B, N, d) or None, kl_bound) of every shape and scale."""
    batch = draw(st.integers(1, 3))
    n = draw(st.integers(2, 48))
    dim = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**31 - 1))
    value_kind = draw(st.sampled_from(VALUE_KINDS))
    feature_kind = draw(st.sampled_from(FEATURE_KINDS))
    scale = 10.0 ** draw(st.integers(-12, 12))
    offset = draw(st.sampled_from([0.0, 1.0, -1e6, 1e9, -1e12]))
    feature_scale = 10.0 ** draw(st.integers(-8, 8))
    kl_bound = math.exp(draw(st.floats(math.log(1e-4), math.log(20.0))))

    g = torch.Generator().manual_seed(seed)
    f64 = {"dtype": torch.float64}
    x = torch.randn(batch, n, dim, generator=g, **f64)
    if value_kind == "random":
        values = torch.randn(batch, n, generator=g, **f64)
    elif value_kind == "quadratic":
        values = -(x**2).sum(-1) + 0.1 * torch.randn(batch, n, generator=g, **f64)
    elif value_kind == "ties":
        values = torch.randint(0, 3, (batch, n), generator=g).to(torch.float64)
    elif value_kind == "constant":
        values = torch.zeros(batch, n, **f64)
    elif value_kind == "outlier":
        values = torch.zeros(batch, n, **f64)
        values[:, 0] = 1.0
    else:  # two_levels: half the samples far better than the rest
        values = (torch.arange(n) < n // 2).to(torch.float64).expand(batch, n).clone()
    values = offset + scale * values

    if feature_kind == "none":
        features = None
    else:
        features = feature_scale * x
        if feature_kind == "constant_column":
            features[..., 0] = 3.0 * feature_scale
        elif feature_kind == "duplicated_columns":
            features = torch.cat([features, features[..., :1]], dim=-1)
        elif feature_kind == "explains_values":
            features = torch.cat([features, values[..., None] * feature_scale], dim=-1)
        elif feature_kind == "wide":  # more features than samples
            features = feature_scale * torch.randn(batch, n, n + 3, generator=g, **f64)
    return values, features, kl_bound


def _assert_valid(sol, values, kl_bound, tol=1e-6):
    """The weights are a finite probability vector within the bound; the rest is finite."""
    w = sol.weights
    assert w.shape == values.shape and w.dtype == torch.float64
    assert torch.isfinite(w).all(), "non-finite weights"
    assert (w >= 0).all()
    assert torch.allclose(w.sum(-1), torch.ones(w.shape[0], dtype=torch.float64), atol=1e-9)
    for name in ("eta", "kl", "feature_error", "log_temperature"):
        assert torch.isfinite(getattr(sol, name)).all(), f"non-finite {name}"
    assert (sol.eta >= 0).all()
    # KL(w‖uniform) computed here, independently of the solver's own figure.
    n = w.shape[-1]
    kl = torch.where(w > 0, w * torch.log(w * n), torch.zeros_like(w)).sum(-1)
    assert (kl <= kl_bound + tol).all(), (kl, kl_bound)
    assert torch.allclose(kl, sol.kl, atol=1e-8)


@examples(80)
@given(dual_problems())
def test_newton_weights_are_always_a_finite_distribution_within_the_bound(problem):
    """And where no fallback was taken, both identities hold: KL = ε if the bound is active
    (≤ ε if not), features matched."""
    values, features, kl_bound = problem
    sol = solve_dual(values, features, kl_bound=kl_bound)
    _assert_valid(sol, values, kl_bound)
    ok = ~sol.fallback
    assert (sol.feature_error[ok] <= 1e-6).all()
    active = ok & sol.bound_active
    assert ((sol.kl[active] - kl_bound).abs() <= 1e-6).all()
    assert (sol.kl[ok & ~sol.bound_active] <= kl_bound + 1e-6).all()


@examples(15)
@given(dual_problems())
def test_lbfgs_weights_are_always_a_finite_distribution_within_the_bound(problem):
    values, features, kl_bound = problem
    sol = solve_dual(values, features, kl_bound=kl_bound, solver="lbfgs", max_iterations=60)
    _assert_valid(sol, values, kl_bound)


@examples(40)
@given(dual_problems(), st.integers(0, 2**31 - 1))
def test_the_weights_ignore_the_order_of_the_samples(problem, seed):
    """Permuting the samples permutes the weights (the dual is a function of the set)."""
    values, features, kl_bound = problem
    perm = torch.randperm(values.shape[1], generator=torch.Generator().manual_seed(seed))
    sol = solve_dual(values, features, kl_bound=kl_bound)
    permuted = solve_dual(
        values[:, perm], None if features is None else features[:, perm], kl_bound=kl_bound
    )
    _assert_valid(permuted, values, kl_bound)
    assert torch.equal(sol.fallback, permuted.fallback)
    assert (sol.weights[:, perm] - permuted.weights).abs().sum(-1).max() < 1e-5


@examples(40)
@given(dual_problems(), st.sampled_from([1e-3, 1.0, 1e3]), st.floats(-1e3, 1e3))
def test_shifting_the_values_by_a_constant_leaves_the_weights(problem, factor, shift):
    """A and A + c give the same weights (log-sum-exp with the maximum taken out)."""
    values, features, kl_bound = problem
    c = shift * factor * (values.abs().max() + 1.0)
    sol = solve_dual(values, features, kl_bound=kl_bound)
    shifted = solve_dual(values + c, features, kl_bound=kl_bound)
    _assert_valid(shifted, values, kl_bound)
    # Adding c costs the values ~|c|·1e-16 of absolute precision; judge on the scale left.
    spread = (values.max(-1).values - values.min(-1).values).min()
    if spread > 1e-6 * abs(c):
        assert (sol.weights - shifted.weights).abs().sum(-1).max() < 1e-4


@st.composite
def extreme_problems(draw):
    """Finite problems of any magnitude: values and features from 1e-300 to ~1e308, with
    offsets up to half the largest float64 (so their differences overflow)."""
    batch = draw(st.integers(1, 3))
    n = draw(st.integers(2, 40))
    dim = draw(st.integers(0, 3))
    seed = draw(st.integers(0, 2**31 - 1))
    huge = torch.finfo(torch.float64).max
    value_scale = 10.0 ** draw(st.integers(-300, 306))
    value_offset = draw(st.sampled_from([0.0, 0.5, -0.5])) * huge
    feature_scale = 10.0 ** draw(st.integers(-300, 306))
    feature_offset = draw(st.sampled_from([0.0, 0.5, -0.5])) * huge
    explains = draw(st.booleans())
    kl_bound = math.exp(draw(st.floats(math.log(1e-4), math.log(20.0))))

    g = torch.Generator().manual_seed(seed)
    f64 = {"dtype": torch.float64}
    # randn/8 stays below 1 in magnitude here, so scale·randn/8 and the offsets cannot overflow
    unit = (torch.randn(batch, n, generator=g, **f64) / 8).clamp(-1, 1)
    values = value_offset + 0.25 * value_scale * unit
    if dim == 0:
        return values, None, kl_bound
    x = (torch.randn(batch, n, dim, generator=g, **f64) / 8).clamp(-1, 1)
    features = feature_offset + 0.25 * feature_scale * x
    if explains:
        features = torch.cat([features, values[..., None]], dim=-1)
    return values, features, kl_bound


@examples(40)
@given(extreme_problems())
def test_weights_are_a_finite_distribution_for_finite_inputs_of_any_magnitude(problem):
    """Finite inputs, however large or small, give finite normalised weights with KL ≤ ε,
    and where no fallback was taken both identities hold."""
    values, features, kl_bound = problem
    assert torch.isfinite(values).all()
    sol = solve_dual(values, features, kl_bound=kl_bound)
    _assert_valid(sol, values, kl_bound)
    ok = ~sol.fallback
    assert (sol.feature_error[ok] <= 1e-6).all()
    assert ((sol.kl[ok & sol.bound_active] - kl_bound).abs() <= 1e-6).all()
