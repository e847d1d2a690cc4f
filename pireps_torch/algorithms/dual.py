"""The PI-REPS dual (ALGORITHM.md §2 step 4), scale-free, batched over independent problems.

Each problem b has values A_b (N,) and features φ_b (N, d). With z = (A − θᵀφ)/(η+1) the dual is

    g(θ, η) = (η+1) · log mean exp(z) + η ε + θᵀφ̂,        η ≥ 0,

and the weights are w = softmax(z). At the optimum Σ w φ = φ̂ and, where the bound is active,
KL(w‖uniform) = ε. We solve it in the scale-free variables of §2 "Numerics": with
s = std(A), Ā = (A − max A)/s, the temperature in units of s is ν = 1/s + e^β (so η = s e^β ≥ 0)
and the multipliers are taken relative to it (θ = (η+1)θ̃), giving the objective (g − max A)/s =

    G(θ̃, β) = ν · [ log mean exp(z) + θ̃ᵀφ̂ + ε ] − ε/s,     z = Ā/ν − θ̃ᵀφ.

The features are whitened per problem first (centred, so φ̂ = 0, and decorrelated, dropping
directions without variance). That leaves the solution unchanged and makes the problem
well conditioned for quasi-Newton methods; the identities are checked afterwards in
standardised units of the features as given.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

log = logging.getLogger(__name__)

SOLVERS = ("newton", "lbfgs")

# η below this counts as zero: the KL bound is inactive (the temperature is 1 to 1e-8).
_INACTIVE_ETA = 1e-8
# Range of the scale-free log-temperature β: e^β ∈ [1e-10/s, 1e8].
_BETA_MAX = math.log(1e8)


@dataclass(frozen=True)
class DualSolution:
    """Weights and diagnostics for B dual problems.

    Attributes:
        weights: normalised weights w, shape (B, N), each row sums to 1.
        eta: the KL multiplier η ≥ 0, shape (B,).
        kl: KL(w‖uniform) achieved, shape (B,).
        feature_error: max_j |Σ_i w_i φ_ij − φ̂_j| / std_j, shape (B,).
        iterations: solver iterations per problem, shape (B,).
        fallback: problems whose solve failed its checks and took the fallback weights, (B,).
        bound_active: problems where η > 0 (so KL = ε is expected), shape (B,).
        log_temperature: the scale-free β of each problem (η = s e^β), shape (B,).
    """

    weights: torch.Tensor
    eta: torch.Tensor
    kl: torch.Tensor
    feature_error: torch.Tensor
    iterations: torch.Tensor
    fallback: torch.Tensor
    bound_active: torch.Tensor
    log_temperature: torch.Tensor

    @property
    def effective_sample_size(self) -> torch.Tensor:
        """1 / Σ w², shape (B,)."""
        return 1.0 / (self.weights**2).sum(dim=-1)


@dataclass(frozen=True)
class _Problem:
    """A batch of dual problems in scale-free form (see the module docstring)."""

    abar: torch.Tensor  # (B, N) the values less their fit on φ, shifted ≤ 0, std 1 (or all 0)
    scale: torch.Tensor  # (B,) s, the std of that residual
    phi: torch.Tensor  # (B, N, k) whitened, centred features
    centred: torch.Tensor  # (B, N, d) the given features minus their mean
    feature_std: torch.Tensor  # (B, d)
    kl_bound: float

    @property
    def beta_min(self) -> torch.Tensor:
        return torch.log(1e-10 / self.scale)


def _prepare(values: torch.Tensor, features: torch.Tensor | None, kl_bound: float) -> _Problem:
    if values.ndim != 2:
        raise ValueError(f"values must have shape (B, N), got {tuple(values.shape)}")
    batch, n = values.shape
    if n < 2:
        raise ValueError(f"the dual needs at least 2 samples, got N = {n}")
    if not kl_bound > 0:
        raise ValueError(f"kl_bound must be > 0, got {kl_bound}")
    values = values.to(torch.float64)
    bad = ~torch.isfinite(values).all(dim=-1)
    if bad.any():
        raise ValueError(f"values contain NaN or Inf in problems {bad.nonzero().flatten().tolist()}")
    if features is None:
        features = values.new_zeros(batch, n, 0)
    if features.ndim != 3 or features.shape[:2] != values.shape:
        raise ValueError(
            f"features must have shape (B, N, d) = ({batch}, {n}, d), got {tuple(features.shape)}"
        )
    features = features.to(torch.float64)
    bad = ~torch.isfinite(features).flatten(1).all(dim=-1)
    if bad.any():
        raise ValueError(f"features contain NaN or Inf in problems {bad.nonzero().flatten().tolist()}")

    centred = features - features.mean(dim=-2, keepdim=True)
    cov = centred.transpose(-1, -2) @ centred / n  # (B, d, d)
    feature_std = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()
    phi = _whiten(centred, cov, feature_std)

    # With centred features (φ̂ = 0) the dual for A and for A − cᵀφ have the same weights
    # (θ shifts by c). Taking out the least-squares fit of A on φ first leaves the part
    # of A the features cannot explain, so θ̃ stays O(1) even where φ explains almost all
    # of A (the last steps of the swing-up) and the problem stays well conditioned.
    fit = (phi.transpose(-1, -2) @ (values - values.mean(dim=-1, keepdim=True))[:, :, None]) / n
    residual = values - (phi @ fit).squeeze(-1)
    top = residual.max(dim=-1, keepdim=True).values
    scale = residual.std(dim=-1, correction=0)
    degenerate = ~(scale > 1e-300)  # nothing left to explain: uniform weights are optimal
    scale = torch.where(degenerate, torch.ones_like(scale), scale)
    abar = (residual - top) / scale[:, None]
    return _Problem(abar, scale, phi, centred, feature_std, kl_bound)


def _whiten(centred: torch.Tensor, cov: torch.Tensor, feature_std: torch.Tensor) -> torch.Tensor:
    """φ W with W = V diag(λ^-1/2) on the directions with variance, zero elsewhere (B, N, d)."""
    if centred.shape[-1] == 0:
        return centred
    unit = torch.where(feature_std > 0, feature_std, torch.ones_like(feature_std))
    corr = cov / (unit[:, :, None] * unit[:, None, :])
    evals, evecs = torch.linalg.eigh(corr)
    keep = evals > 1e-10 * evals.amax(dim=-1, keepdim=True).clamp_min(1e-300)
    inv_sqrt = torch.where(keep, evals.clamp_min(1e-300).rsqrt(), torch.zeros_like(evals))
    return centred @ (evecs * inv_sqrt[:, None, :] / unit[:, :, None])


def _logits(p: _Problem, theta: torch.Tensor, beta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """z = Ā/ν − θ̃ᵀφ, shape (B, N), and ν, shape (B,)."""
    nu = 1.0 / p.scale + beta.exp()
    z = p.abar / nu[:, None] - (p.phi @ theta[:, :, None]).squeeze(-1)
    return z, nu


def _objective(p: _Problem, theta: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """G(θ̃, β) up to a constant, shape (B,) (φ̂ = 0 for the centred, whitened features)."""
    z, nu = _logits(p, theta, beta)
    return nu * (torch.logsumexp(z, dim=-1) - math.log(z.shape[-1]) + p.kl_bound)


def _kl(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights softmax(z) and KL(w‖uniform) = Σ w log(N w), each per problem."""
    w = torch.softmax(z, dim=-1)
    log_mean = torch.logsumexp(z, dim=-1) - math.log(z.shape[-1])
    return w, (w * z).sum(dim=-1) - log_mean


def _derivatives(p: _Problem, theta: torch.Tensor, beta: torch.Tensor):
    """Closed-form gradient and Hessian of G in (θ̃, β) (ALGORITHM.md §2 "Derivatives").

    Returns:
        grad (B, k+1), hess (B, k+1, k+1), the feature residual E_w φ (B, k) and KL (B,).
    """
    z, nu = _logits(p, theta, beta)
    w, kl = _kl(z)
    e = beta.exp()
    mean_phi = (w[:, None, :] @ p.phi).squeeze(-2)  # (B, k)
    mean_a = (w * p.abar).sum(dim=-1)
    d_phi = p.phi - mean_phi[:, None, :]
    d_a = p.abar - mean_a[:, None]
    w_phi = w[:, :, None] * d_phi
    cov_phi = w_phi.transpose(-1, -2) @ d_phi  # (B, k, k)
    cov_phi_a = (w_phi * d_a[:, :, None]).sum(dim=-2)  # (B, k)
    var_a = (w * d_a * d_a).sum(dim=-1)

    g_theta = -nu[:, None] * mean_phi
    g_nu = p.kl_bound - kl - (theta * mean_phi).sum(dim=-1)
    h_tn = -mean_phi + cov_phi_a / nu[:, None]
    h_nn = var_a / nu**3

    k = theta.shape[-1]
    grad = torch.cat([g_theta, (e * g_nu)[:, None]], dim=-1)
    hess = theta.new_empty(theta.shape[0], k + 1, k + 1)
    hess[:, :k, :k] = nu[:, None, None] * cov_phi
    hess[:, :k, k] = e[:, None] * h_tn
    hess[:, k, :k] = e[:, None] * h_tn
    hess[:, k, k] = e * e * h_nn + e * g_nu
    return grad, hess, mean_phi, kl


def _max_abs(x: torch.Tensor) -> torch.Tensor:
    """max |x| over the last dimension, 0 where it is empty; shape x.shape[:-1]."""
    if x.shape[-1] == 0:
        return x.new_zeros(x.shape[:-1])
    return x.abs().amax(dim=-1)


def _converged(p: _Problem, beta, mean_phi, kl, tol: float) -> torch.Tensor:
    feat_ok = _max_abs(mean_phi) <= tol
    at_floor = beta <= p.beta_min + 1e-9
    kl_ok = torch.where(at_floor, kl <= p.kl_bound + tol, (kl - p.kl_bound).abs() <= tol)
    return feat_ok & kl_ok


def _solve_newton(p: _Problem, beta0: torch.Tensor, max_iterations: int, tol: float):
    """Levenberg–Marquardt damped Newton, each problem with its own damping and stopping test."""
    batch, _, k = p.phi.shape
    theta = p.phi.new_zeros(batch, k)
    beta = beta0.clone()
    damping = p.phi.new_full((batch,), 1e-4)
    iterations = torch.zeros(batch, dtype=torch.long)
    done = torch.zeros(batch, dtype=torch.bool)
    value = _objective(p, theta, beta)
    eye = torch.eye(k + 1, dtype=theta.dtype, device=theta.device)
    for _ in range(max_iterations):
        grad, hess, mean_phi, kl = _derivatives(p, theta, beta)
        done = done | _converged(p, beta, mean_phi, kl, tol) | (damping > 1e12)
        if done.all():
            break
        # At the floor of β with the gradient pushing further down, fix β (projected step).
        pinned = (beta <= p.beta_min + 1e-9) & (grad[:, k] > 0)
        grad[:, k] = torch.where(pinned, 0.0, grad[:, k])
        hess[:, k, :k] = torch.where(pinned[:, None], 0.0, hess[:, k, :k])
        hess[:, :k, k] = torch.where(pinned[:, None], 0.0, hess[:, :k, k])
        hess[:, k, k] = torch.where(pinned, 1.0, hess[:, k, k])
        diag = torch.diagonal(hess, dim1=-2, dim2=-1).abs()
        diag = diag + 1e-12 * diag.amax(dim=-1, keepdim=True) + 1e-300
        step = torch.linalg.solve(hess + damping[:, None, None] * diag[:, :, None] * eye, -grad)
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        new_theta = theta + step[:, :k]
        new_beta = torch.maximum(torch.clamp(beta + step[:, k], max=_BETA_MAX), p.beta_min)
        new_value = _objective(p, new_theta, new_beta)
        accept = ~done & torch.isfinite(new_value) & (new_value <= value + 1e-13 * value.abs())
        theta = torch.where(accept[:, None], new_theta, theta)
        beta = torch.where(accept, new_beta, beta)
        value = torch.where(accept, new_value, value)
        damping = torch.where(accept, (damping / 3).clamp_min(1e-12), damping * 5)
        iterations += (~done).long()
    return theta, beta, iterations


def _solve_lbfgs(p: _Problem, beta0: torch.Tensor, max_iterations: int, tol: float):
    """torch.optim.LBFGS with strong-Wolfe line search, one optimiser per problem.

    Each problem gets its own curvature memory and step length (stacking them into one
    optimiser couples them through a single line search, ALGORITHM.md §2). Rounds of LBFGS
    restart from the last iterate until the identities hold or the budget is spent.
    """
    batch, _, k = p.phi.shape
    thetas, betas, counts = [], [], []
    for b in range(batch):
        sub = _Problem(
            p.abar[b : b + 1], p.scale[b : b + 1], p.phi[b : b + 1], p.centred[b : b + 1],
            p.feature_std[b : b + 1], p.kl_bound,
        )
        params = torch.cat([p.phi.new_zeros(k), beta0[b : b + 1]]).requires_grad_(True)
        optimizer = torch.optim.LBFGS(
            [params], lr=1.0, max_iter=10, history_size=20, tolerance_grad=1e-14,
            tolerance_change=1e-16, line_search_fn="strong_wolfe",
        )

        def closure() -> torch.Tensor:
            optimizer.zero_grad()
            value = _objective(sub, params[None, :k], params[None, k]).sum()
            value.backward()
            return value

        used = 0
        while used < max_iterations:
            optimizer.step(closure)
            used = optimizer.state[params]["n_iter"]
            with torch.no_grad():
                beta = torch.maximum(params[k:].clamp(max=_BETA_MAX), sub.beta_min)
                z, _ = _logits(sub, params[None, :k], beta)
                w, kl = _kl(z)
                mean_phi = (w[:, None, :] @ sub.phi).squeeze(-2)
                if _converged(sub, beta, mean_phi, kl, tol).all():
                    break
            if optimizer.state[params].get("prev_loss") is None:
                break
        thetas.append(params.detach()[:k])
        betas.append(params.detach()[k].clamp(min=sub.beta_min.item(), max=_BETA_MAX))
        counts.append(used)
    return torch.stack(thetas), torch.stack(betas), torch.tensor(counts)


def _solve_temperature(p: _Problem, iterations: int = 80) -> torch.Tensor:
    """β with KL(softmax(Ā/ν)) = ε at θ = 0 by bisection (the "no features" dual).

    Always feasible: KL falls monotonically from its value at η = 0 to 0 as ν grows; where
    even η = 0 stays within the bound, η = 0 (β at its floor) is the solution.
    """
    lo = p.beta_min.clone()
    hi = torch.full_like(lo, _BETA_MAX)
    zeros = p.phi.new_zeros(p.phi.shape[0], p.phi.shape[-1])
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        _, kl = _kl(_logits(p, zeros, mid)[0])
        too_greedy = kl > p.kl_bound
        lo = torch.where(too_greedy, mid, lo)
        hi = torch.where(too_greedy, hi, mid)
    _, kl_floor = _kl(_logits(p, zeros, p.beta_min)[0])
    return torch.where(kl_floor <= p.kl_bound, p.beta_min, hi)


def solve_dual(
    values: torch.Tensor,
    features: torch.Tensor | None,
    *,
    kl_bound: float,
    solver: str = "newton",
    max_iterations: int = 200,
    tolerance: float = 1e-8,
    check_tolerance: float = 1e-6,
) -> DualSolution:
    """Solve B independent PI-REPS duals and return their weights (ALGORITHM.md §2 step 4).

    Args:
        values: A, shape (B, N): path values (rewards/λ minus log-ratio to come).
        features: φ, shape (B, N, d), or None for the "no features" variant (θ ≡ 0).
        kl_bound: ε > 0.
        solver: "newton" (batched damped Newton, closed-form Hessian) or "lbfgs"
            (torch.optim.LBFGS per problem, strong Wolfe).
        max_iterations: iteration budget per problem.
        tolerance: the solver's stopping test on both identities (whitened feature units).
        check_tolerance: the identity check after solving; a problem that fails it (or is
            not finite) takes the fallback weights (θ = 0, η from a 1-D search).

    Returns:
        A `DualSolution` (all float64).
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    p = _prepare(values, features, kl_bound)
    batch = p.abar.shape[0]
    # Start every problem at β = 0: a temperature of one std of the residual values, where
    # the weights are smooth and the Hessian well conditioned. (Warm starts from the last
    # iteration were measured to hurt: a slightly too cold start puts all weight on a few
    # samples, where Cov_w(φ) is singular and the problem is nearly flat.)
    beta0 = p.phi.new_zeros(batch)

    fallback_beta = _solve_temperature(p)
    zeros = p.phi.new_zeros(batch, p.phi.shape[-1])
    if p.phi.shape[-1] == 0:
        theta, beta, iterations = zeros, fallback_beta, torch.zeros(batch, dtype=torch.long)
    elif solver == "newton":
        theta, beta, iterations = _solve_newton(p, beta0, max_iterations, tolerance)
    else:
        theta, beta, iterations = _solve_lbfgs(p, beta0, max_iterations, tolerance)

    weights, kl, feature_error = _check(p, theta, beta)
    active = beta > p.beta_min + 1e-9
    ok = torch.isfinite(weights).all(dim=-1) & (feature_error <= check_tolerance)
    ok &= torch.where(active, (kl - kl_bound).abs() <= check_tolerance, kl <= kl_bound + check_tolerance)
    fallback = ~ok
    if fallback.any():
        log.warning(
            "dual: %d of %d problems failed the identity check; using the θ = 0 fallback",
            int(fallback.sum()), batch,
        )
        theta = torch.where(fallback[:, None], zeros, theta)
        beta = torch.where(fallback, fallback_beta, beta)
        weights, kl, feature_error = _check(p, theta, beta)
        active = beta > p.beta_min + 1e-9
    eta = p.scale * beta.exp()
    eta = torch.where(active & (eta > _INACTIVE_ETA), eta, torch.zeros_like(eta))
    return DualSolution(weights, eta, kl, feature_error, iterations, fallback, active, beta)


def _check(p: _Problem, theta: torch.Tensor, beta: torch.Tensor):
    """Weights, KL and the feature error in standardised units of the given features."""
    z, _ = _logits(p, theta, beta)
    w, kl = _kl(z)
    residual = (w[:, None, :] @ p.centred).squeeze(-2)  # Σ w φ − φ̂, (B, d)
    std = torch.where(p.feature_std > 0, p.feature_std, torch.ones_like(p.feature_std))
    error = _max_abs(residual / std)
    return w, kl, error
