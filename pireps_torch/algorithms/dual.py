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
from dataclasses import dataclass, fields

import torch

from pireps_torch.validation import (
    check_bool,
    check_choice,
    check_positive,
    check_positive_int,
)

log = logging.getLogger(__name__)

SOLVERS = ("newton", "lbfgs")

# η below this counts as zero: the KL bound is inactive (the temperature is 1 to 1e-8).
_INACTIVE_ETA = 1e-8
# Range of the scale-free log-temperature β: e^β ∈ [1e-10/s, 1e8].
_BETA_MAX = math.log(1e8)
# The batched Newton solver takes the problems in groups of about this many values (B × N).
_GROUP_ELEMENTS = 2**18
# From this many samples on, Newton first solves each problem on an evenly strided subset of
# _SUBSAMPLE samples, in the full problem's own scale-free coordinates, and starts the full
# solve there: a few full-size iterations instead of 30-50 (the iteration count grows with
# N, docs/performance.md). Smaller N (every default run) is solved exactly as before.
_SUBSAMPLE_FROM = 32_768
_SUBSAMPLE = 8_192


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
    # (B, N, k+2) the rows [φ, Ā, 1]: one weighted Gram matrix of it holds every moment the
    # Newton step needs; phi and abar are views into it when _prepare built it.
    design: torch.Tensor | None = None

    @property
    def beta_min(self) -> torch.Tensor:
        return torch.log(1e-10 / self.scale)

    def augmented(self) -> torch.Tensor:
        """The design rows [φ, Ā, 1], shape (B, N, k+2)."""
        if self.design is not None:
            return self.design
        return torch.cat([self.phi, self.abar[..., None], torch.ones_like(self.abar)[..., None]], -1)

    def samples(self, index: torch.Tensor) -> _Problem:
        """The same problems on the samples ``index`` only, in the same coordinates (the
        whitening, centring and scale of the full set, so a solution carries over)."""
        design = None if self.design is None else self.design[:, index]
        k = self.phi.shape[-1]
        return _Problem(
            self.abar[:, index] if design is None else design[..., k], self.scale,
            self.phi[:, index] if design is None else design[..., :k],
            self.centred[:, index], self.feature_std, self.kl_bound, design,
        )

    def select(self, index: torch.Tensor | slice) -> _Problem:
        """The sub-batch of problems ``index`` (a slice keeps views, a LongTensor copies)."""
        design = None if self.design is None else self.design[index]
        k = self.phi.shape[-1]
        return _Problem(
            self.abar[index] if design is None else design[..., k],
            self.scale[index],
            self.phi[index] if design is None else design[..., :k],
            self.centred[index], self.feature_std[index], self.kl_bound, design,
        )


def _validate(
    values: torch.Tensor, features: torch.Tensor | None, kl_bound: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The inputs checked and in float64: values (B, N), features (B, N, d) (d = 0 for None)."""
    for name, x in (("values", values), ("features", features)):
        if x is None and name == "features":
            continue
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.is_complex() or x.dtype == torch.bool:
            raise TypeError(f"{name} must be a real tensor (float or int), got dtype {x.dtype}")
    if values.ndim != 2:
        raise ValueError(f"values must have shape (B, N), got {tuple(values.shape)}")
    batch, n = values.shape
    if n < 2:
        raise ValueError(f"the dual needs at least 2 samples, got N = {n}")
    values = values.to(torch.float64)
    bad = ~_all_finite(values)
    if bad.any():
        raise ValueError(f"values contain NaN or Inf in problems {bad.nonzero().flatten().tolist()}")
    if features is None:
        features = values.new_zeros(batch, n, 0)
    if features.ndim != 3 or features.shape[:2] != values.shape:
        raise ValueError(
            f"features must have shape (B, N, d) = ({batch}, {n}, d), got {tuple(features.shape)}"
        )
    features = features.to(torch.float64)
    bad = ~_all_finite(features.flatten(1))
    if bad.any():
        raise ValueError(f"features contain NaN or Inf in problems {bad.nonzero().flatten().tolist()}")
    return values, features


def _prepare(
    values: torch.Tensor, features: torch.Tensor, kl_bound: float, overwrite: bool = False
) -> _Problem:
    """The scale-free problems of checked float64 inputs (`_validate`)."""
    batch, n = values.shape
    values, unit = _normalised_values(values)
    centred, cov = _centre(features, overwrite)
    feature_std = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()
    # The design rows [φ, Ā, 1] are filled in place: φ straight from the whitening product
    # (at N = 1e5 a separate φ and a concatenation cost 0.8 GB and a pass more).
    k = centred.shape[-1]
    design = centred.new_empty(batch, n, k + 2)
    phi = _whiten(centred, cov, feature_std, out=design[..., :k])

    # With centred features (φ̂ = 0) the dual for A and for A − cᵀφ have the same weights
    # (θ shifts by c). Taking out the least-squares fit of A on φ first leaves the part
    # of A the features cannot explain, so θ̃ stays O(1) even where φ explains almost all
    # of A (the last steps of the swing-up) and the problem stays well conditioned.
    mean = values.mean(dim=-1, keepdim=True)
    deviation = values - mean
    fit = (phi.transpose(-1, -2) @ deviation[:, :, None]) / n
    spread = deviation.abs().amax(dim=-1)
    # Where the values sit far from zero against their spread (an offset of 1e12 on values
    # that differ by 1e-3), A − φ·fit would round to the precision of the offset and erase
    # a residual below it in some orders of the samples and not in others; the residual is
    # taken from the deviations A − mean A there (exact: the values are close to their
    # mean). Elsewhere (every default run) the shift is 0.0, which leaves A's bits alone.
    shift = torch.where(mean.abs() > 4 * spread[:, None], mean, torch.zeros_like(mean))
    residual = (values - shift) - (phi @ fit).squeeze(-1)
    top = residual.max(dim=-1, keepdim=True).values
    scale = residual.std(dim=-1, correction=0)
    # Nothing left to explain, up to the round-off of the fit (e.g. A exactly quadratic in x,
    # or |A| ~ 1e12 explained by a feature): uniform weights are optimal. A residual at
    # round-off level would otherwise be blown up to unit spread and weigh noise.
    noise_floor = 32 * torch.finfo(torch.float64).eps * math.sqrt(phi.shape[-1] + 1) * spread
    degenerate = ~(scale > torch.clamp(noise_floor, min=1e-300))
    design[..., k] = torch.where(degenerate[:, None], 0.0, (residual - top) / scale[:, None])
    design[..., k + 1] = 1.0
    scale = torch.where(degenerate, torch.ones_like(scale), _times_power_of_two(scale, unit))
    return _Problem(design[..., k], scale, design[..., :k], centred, feature_std, kl_bound, design)


# Values or features beyond this magnitude are scaled by a power of two first (exact), so
# that their squares and differences cannot overflow.
_HUGE = 2.0**500


def _exponent(magnitude: torch.Tensor) -> torch.Tensor:
    """The integer e with magnitude = m 2^e, m in [0.5, 1) (0 where magnitude is 0)."""
    return torch.frexp(magnitude).exponent.to(torch.int64)


def _times_power_of_two(x: torch.Tensor, exponent: torch.Tensor) -> torch.Tensor:
    """x 2^exponent, exact unless it under- or overflows; in two halves, so 2^1024 is never
    formed (it overflows where x 2^1024 need not)."""
    half = exponent // 2
    return torch.ldexp(torch.ldexp(x, half), exponent - half)


def _normalised_values(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The values scaled by 2^-e into (-1, 1) where they are huge (e = 0 elsewhere), and e.

    At |A| ~ 1e308 the differences A − mean A and the squares of the standard deviation
    overflow. The scale-free problem only needs A up to a factor (s absorbs it), so those
    problems are solved on A 2^-e and s is multiplied back: the same numbers as without
    the factor, where nothing overflows.
    """
    magnitude = values.abs().amax(dim=-1)
    huge = magnitude > _HUGE
    exponent = torch.where(huge, _exponent(magnitude), 0)
    if bool(huge.any()):
        values = _times_power_of_two(values, -exponent[:, None])
    return values, exponent


# A feature whose first-pass mean leaves its centred samples with a mean above this many of
# their root mean squares is centred once more (below it, the error is far under the
# solver's tolerance and the second pass is skipped, so ordinary features keep their bits).
_RECENTRE = 1e-12


def _centre(features: torch.Tensor, overwrite: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The features less their mean, (B, N, d), and their covariance, (B, d, d).

    A feature with an offset far above its spread (−1e13 + O(10)) keeps the rounding error
    of its computed mean, a few ulps of the offset: its centred samples then have a mean of
    1e-3 of their spread, and which ulps depends on the order of the samples. The dual
    would match Σ w φ to that wrong mean and give order-dependent weights, so those
    features are centred a second time (the deviations are exact, and their own mean is
    computed to their precision). Constant features are left exactly zero that way.
    """
    n = features.shape[-2]
    mean = features.mean(dim=-2, keepdim=True)
    if not bool(torch.isfinite(mean).all()):  # the sum overflowed: features of ~1e305
        features = _normalised_columns(features, ~torch.isfinite(mean).all(dim=-1).flatten())
        overwrite = True  # a fresh copy now
        mean = features.mean(dim=-2, keepdim=True)
    # In place when the caller gives up its features (the largest input: 0.8 GB at N = 1e5).
    centred = features.sub_(mean) if overwrite else features - mean
    cov = centred.transpose(-1, -2) @ centred / n  # (B, d, d)
    if centred.shape[-1] == 0:
        return centred, cov
    # Squares that overflow (features of ~1e160) or underflow (spreads of ~1e-160, which
    # would leave a real feature looking constant): those problems' columns are scaled by
    # powers of two (exact; the weights do not depend on the features' units).
    diag = torch.diagonal(cov, dim1=-2, dim2=-1)
    odd = ~torch.isfinite(cov).flatten(1).all(dim=-1) | (diag < 1 / _HUGE).any(dim=-1)
    if bool(odd.any()):
        scaled = _normalised_columns(centred, odd)
        if scaled is not centred:
            centred = scaled
            cov = centred.transpose(-1, -2) @ centred / n
    rest = centred.mean(dim=-2, keepdim=True)  # what the first pass left, (B, 1, d)
    rms = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()[:, None, :]
    again = rest.abs() > _RECENTRE * rms
    if bool(again.any()):
        redo = again.any(dim=-1).flatten().nonzero().squeeze(-1)
        centred[redo] -= torch.where(again[redo], rest[redo], torch.zeros_like(rest[redo]))
        cov[redo] = centred[redo].transpose(-1, -2) @ centred[redo] / n
    return centred, cov


def _normalised_columns(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """x (B, N, d) with the columns of the problems ``rows`` (B,) whose magnitude is outside
    [1/_HUGE, _HUGE] scaled by a power of two to magnitude in [0.5, 1); x itself if none is."""
    index = rows.nonzero().squeeze(-1)
    magnitude = x[index].abs().amax(dim=-2)  # (b, d)
    out_of_range = (magnitude > _HUGE) | ((magnitude < 1 / _HUGE) & (magnitude > 0))
    if not bool(out_of_range.any()):
        return x
    exponent = torch.where(out_of_range, _exponent(magnitude), 0)
    x = x.clone()
    x[index] = _times_power_of_two(x[index], -exponent[:, None, :])
    return x


def _all_finite(x: torch.Tensor) -> torch.Tensor:
    """Whether each row of a 2-D x (B, M) is finite, shape (B,).

    One sum per row finds it (a NaN or ±Inf anywhere makes the sum non-finite; a sum is
    several times cheaper than a min/max pass at N = 1e5); only rows whose sum is not
    finite, which may also be finite values that overflow when added, are checked exactly.
    """
    if x.shape[-1] == 0:
        return torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
    finite = torch.isfinite(x.sum(dim=-1))
    if not bool(finite.all()):
        suspect = (~finite).nonzero().squeeze(-1)
        finite[suspect] = torch.isfinite(x[suspect]).all(dim=-1)
    return finite


def _whiten(
    centred: torch.Tensor, cov: torch.Tensor, feature_std: torch.Tensor, *, out: torch.Tensor
) -> torch.Tensor:
    """φ W with W = V diag(λ^-1/2) on the directions with variance, zero elsewhere, written
    into ``out`` (B, N, d), which is returned."""
    if centred.shape[-1] == 0:
        return out
    unit = torch.where(feature_std > 0, feature_std, torch.ones_like(feature_std))
    corr = cov / (unit[:, :, None] * unit[:, None, :])
    evals, evecs = torch.linalg.eigh(corr)
    keep = evals > 1e-10 * evals.amax(dim=-1, keepdim=True).clamp_min(1e-300)
    inv_sqrt = torch.where(keep, evals.clamp_min(1e-300).rsqrt(), torch.zeros_like(evals))
    return torch.matmul(centred, evecs * inv_sqrt[:, None, :] / unit[:, :, None], out=out)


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
    return _newton_system(p.augmented(), theta, beta, nu, z, p.kl_bound)


def _newton_system(
    design: torch.Tensor, theta: torch.Tensor, beta: torch.Tensor, nu: torch.Tensor,
    z: torch.Tensor, kl_bound: float, out: torch.Tensor | None = None,
):
    """Gradient and Hessian of G from the logits z (B, N) and the design rows [φ, Ā, 1].

    The weighted Gram matrix Σ_i w_i d_i d_iᵀ of the rows d = [φ, Ā, 1] holds E_w φ, E_w Ā,
    E_w φφᵀ, E_w φĀ and E_w Ā² at once: one elementwise pass and one batched matmul.
    """
    k = theta.shape[-1]
    lse = torch.logsumexp(z, dim=-1)
    w = torch.exp(z - lse[:, None])  # softmax(z)
    kl = (w * z).sum(dim=-1) - (lse - math.log(z.shape[-1]))
    # w d_i for every row, into a buffer the caller keeps across iterations when it has one
    # (at N = 1e5 a fresh (B, N, k+2) tensor per iteration costs more in page faults than
    # the arithmetic)
    scaled = torch.mul(design, w[:, :, None], out=None if out is None else out[: design.shape[0]])
    gram = design.transpose(-1, -2) @ scaled  # (B, k+2, k+2)
    mean = gram[:, : k + 1, k + 1]  # [E_w φ, E_w Ā]
    cov = gram[:, : k + 1, : k + 1] - mean[:, :, None] * mean[:, None, :]
    mean_phi = mean[:, :k]
    cov_phi, cov_phi_a, var_a = cov[:, :k, :k], cov[:, :k, k], cov[:, k, k]
    e = beta.exp()

    g_theta = -nu[:, None] * mean_phi
    g_nu = kl_bound - kl - (theta * mean_phi).sum(dim=-1)
    h_tn = -mean_phi + cov_phi_a / nu[:, None]
    h_nn = var_a / nu**3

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


def _converged(beta, beta_min, kl_bound: float, mean_phi, kl, tol: float) -> torch.Tensor:
    feat_ok = _max_abs(mean_phi) <= tol
    at_floor = beta <= beta_min + 1e-9
    kl_ok = torch.where(at_floor, kl <= kl_bound + tol, (kl - kl_bound).abs() <= tol)
    return feat_ok & kl_ok


def _drop_rows(t: torch.Tensor, keep: torch.Tensor, in_place: bool) -> torch.Tensor:
    """t[keep] for an increasing index ``keep``; in place, by moving the kept rows forward.

    In place avoids a fresh allocation of the largest tensor (the design rows, ~1 GB at
    N = 1e5) at every compaction; it is safe because keep[i] ≥ i.
    """
    if not in_place:
        return t[keep]
    for i, j in enumerate(keep.tolist()):
        if i != j:
            t[i].copy_(t[j])
    return t[: keep.numel()]


def _solve_newton(
    p: _Problem, beta0: torch.Tensor, max_iterations: int, tol: float,
    theta0: torch.Tensor | None = None,
):
    """Levenberg–Marquardt damped Newton, each problem with its own damping and stopping test.

    The batch is compacted as problems converge, so the late iterations of the slowest
    problems do not pay for the finished ones; each iteration costs one weighted Gram matrix
    of the design rows (the Hessian) and one matrix-vector product (the trial point's
    logits, reused as the next iterate's when the step is accepted).

    Returns:
        θ̃ (B, k), β (B,), the iterations per problem (B,) and whether each problem met
        the stopping test (B,); False where it stalled or ran out of iterations.
    """
    batch, _, k = p.phi.shape
    theta_out = p.phi.new_zeros(batch, k)
    beta_out = beta0.clone()
    device = p.phi.device
    iterations = torch.zeros(batch, dtype=torch.long, device=device)
    index = torch.arange(batch, device=device)  # the problems still being solved
    design, beta_min, inv_scale = p.augmented(), p.beta_min, 1.0 / p.scale
    owned = False  # design is the caller's until the first compaction copies it
    theta = theta_out.clone() if theta0 is None else theta0.clone()
    beta = beta0.clone()
    damping = p.phi.new_full((batch,), 1e-4)
    eye = torch.eye(k + 1, dtype=theta.dtype, device=theta.device)

    def logits(theta: torch.Tensor, beta: torch.Tensor):
        nu = inv_scale + beta.exp()
        coef = torch.cat([-theta, (1.0 / nu)[:, None], torch.zeros_like(nu)[:, None]], dim=-1)
        return (design @ coef[:, :, None]).squeeze(-1), nu  # z = Ā/ν − θ̃ᵀφ, (B', N)

    def objective(z: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
        return nu * (torch.logsumexp(z, dim=-1) - math.log(z.shape[-1]) + p.kl_bound)

    z, nu = logits(theta, beta)
    value = objective(z, nu)
    done = torch.zeros(batch, dtype=torch.bool, device=device)
    converged = torch.zeros(batch, dtype=torch.bool, device=device)  # done by the stopping test
    converged_out = converged.clone()
    buffer = torch.empty_like(design)
    for _ in range(max_iterations):
        grad, hess, mean_phi, kl = _newton_system(design, theta, beta, nu, z, p.kl_bound, buffer)
        converged = converged | _converged(beta, beta_min, p.kl_bound, mean_phi, kl, tol)
        done = done | converged | (damping > 1e12)
        if done.all():
            break
        if done.sum() * 4 >= done.numel():  # compact: drop the finished problems' rows
            theta_out[index[done]], beta_out[index[done]] = theta[done], beta[done]
            converged_out[index[done]] = converged[done]
            keep = (~done).nonzero().squeeze(-1)
            design, owned = _drop_rows(design, keep, owned), True
            index, beta_min, inv_scale = index[keep], beta_min[keep], inv_scale[keep]
            theta, beta, nu, z, value, damping = (
                t[keep] for t in (theta, beta, nu, z, value, damping)
            )
            grad, hess, done, converged = grad[keep], hess[keep], done[keep], converged[keep]
        # At the floor of β with the gradient pushing further down, fix β (projected step).
        pinned = (beta <= beta_min + 1e-9) & (grad[:, k] > 0)
        grad[:, k] = torch.where(pinned, 0.0, grad[:, k])
        hess[:, k, :k] = torch.where(pinned[:, None], 0.0, hess[:, k, :k])
        hess[:, :k, k] = torch.where(pinned[:, None], 0.0, hess[:, :k, k])
        hess[:, k, k] = torch.where(pinned, 1.0, hess[:, k, k])
        diag = torch.diagonal(hess, dim1=-2, dim2=-1).abs()
        diag = diag + 1e-12 * diag.amax(dim=-1, keepdim=True) + 1e-300
        step = torch.linalg.solve(hess + damping[:, None, None] * diag[:, :, None] * eye, -grad)
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        new_theta = theta + step[:, :k]
        new_beta = torch.maximum(torch.clamp(beta + step[:, k], max=_BETA_MAX), beta_min)
        new_z, new_nu = logits(new_theta, new_beta)
        new_value = objective(new_z, new_nu)
        accept = ~done & torch.isfinite(new_value) & (new_value <= value + 1e-13 * value.abs())
        theta = torch.where(accept[:, None], new_theta, theta)
        beta = torch.where(accept, new_beta, beta)
        nu = torch.where(accept, new_nu, nu)
        z = torch.where(accept[:, None], new_z, z)
        value = torch.where(accept, new_value, value)
        damping = torch.where(accept, (damping / 3).clamp_min(1e-12), damping * 5)
        iterations[index] += (~done).long()
    theta_out[index], beta_out[index], converged_out[index] = theta, beta, converged
    return theta_out, beta_out, iterations, converged_out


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
                if _converged(beta, sub.beta_min, sub.kl_bound, mean_phi, kl, tol).all():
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
    overwrite_features: bool = False,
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
        overwrite_features: let the solver centre ``features`` in place (float64 features
            are then left centred: their mean over the samples subtracted). Saves a copy
            of the largest input, 0.8 GB at 70 × 10⁵ × 14; the result is the same.

    Returns:
        A `DualSolution` (all float64).
    """
    check_choice("solver", solver, SOLVERS)
    check_positive("kl_bound", kl_bound)
    check_positive_int("max_iterations", max_iterations)
    check_positive("tolerance", tolerance)
    check_positive("check_tolerance", check_tolerance)
    check_bool("overwrite_features", overwrite_features)
    values, features = _validate(values, features, kl_bound)
    batch, n = values.shape
    # Prepared and solved in blocks of about _GROUP_ELEMENTS values (all 70 steps at once
    # at N = 800): at large N a block's design rows (~25 MB) stay in cache and their memory
    # is reused from block to block, where one design for all problems (0.9 GB at 70 × 10⁵)
    # would be paged in fresh and streamed from DRAM in every pass.
    size = max(1, _GROUP_ELEMENTS // n)
    blocks = [
        _solve_block(
            values[i : i + size], features[i : i + size], kl_bound, solver, max_iterations,
            tolerance, check_tolerance, overwrite_features,
        )
        for i in range(0, batch, size)
    ]
    solution = DualSolution(
        *(torch.cat([getattr(b, f.name) for b in blocks]) for f in fields(DualSolution))
    )
    if solution.fallback.any():
        log.warning(
            "dual: %d of %d problems failed the identity check; using the θ = 0 fallback",
            int(solution.fallback.sum()), batch,
        )
    return solution


def _solve_block(
    values: torch.Tensor, features: torch.Tensor, kl_bound: float, solver: str,
    max_iterations: int, tolerance: float, check_tolerance: float, overwrite: bool,
) -> DualSolution:
    """`solve_dual` for one block of problems, from checked inputs, without logging."""
    p = _prepare(values, features, kl_bound, overwrite)
    batch = p.abar.shape[0]
    # Start every problem at β = 0: a temperature of one std of the residual values, where
    # the weights are smooth and the Hessian well conditioned. (Warm starts from the last
    # iteration were measured to hurt: a slightly too cold start puts all weight on a few
    # samples, where Cov_w(φ) is singular and the problem is nearly flat.)
    beta0 = p.phi.new_zeros(batch)

    zeros = p.phi.new_zeros(batch, p.phi.shape[-1])
    if p.phi.shape[-1] == 0:
        beta = _solve_temperature(p)
        theta, iterations = zeros, torch.zeros(batch, dtype=torch.long, device=zeros.device)
    elif solver == "newton":
        theta, beta, iterations = _solve_warm_started(p, beta0, max_iterations, tolerance)
    else:
        theta, beta, iterations = _solve_lbfgs(p, beta0, max_iterations, tolerance)

    weights, kl, feature_error = _check(p, theta, beta)
    active = beta > p.beta_min + 1e-9
    ok = torch.isfinite(weights).all(dim=-1) & (feature_error <= check_tolerance)
    ok &= torch.where(active, (kl - kl_bound).abs() <= check_tolerance, kl <= kl_bound + check_tolerance)
    fallback = ~ok
    if fallback.any():
        # The 1-D search runs on the failed problems only: they are rare.
        failed = fallback.nonzero().squeeze(-1)
        theta = torch.where(fallback[:, None], zeros, theta)
        beta = beta.index_put((failed,), _solve_temperature(p.select(failed)))
        weights, kl, feature_error = _check(p, theta, beta)
        active = beta > p.beta_min + 1e-9
    # s e^β overflows only for values of magnitude ~1e308; η then saturates at the largest
    # float64 (β, `log_temperature`, stays exact).
    eta = (p.scale * beta.exp()).clamp(max=torch.finfo(torch.float64).max)
    eta = torch.where(active & (eta > _INACTIVE_ETA), eta, torch.zeros_like(eta))
    return DualSolution(weights, eta, kl, feature_error, iterations, fallback, active, beta)


def _solve_warm_started(p: _Problem, beta0: torch.Tensor, max_iterations: int, tolerance: float):
    """Newton on one block of problems (`solve_dual` passes about _GROUP_ELEMENTS values at
    a time, so an iteration's (problems × N) temporaries stay in cache at large N).

    From _SUBSAMPLE_FROM samples on, every problem is first solved on an evenly strided
    subset (`_Problem.samples`) and the full solve starts there; a problem the warm start
    leaves unconverged is solved again cold.
    """
    num = p.abar.shape[1]
    if num < _SUBSAMPLE_FROM:
        theta, beta, count, _ = _solve_newton(p, beta0, max_iterations, tolerance)
        return theta, beta, count
    subset = torch.arange(0, num, num // _SUBSAMPLE, device=p.abar.device)
    theta0, start, _, _ = _solve_newton(p.samples(subset), beta0, max_iterations, tolerance)
    theta, beta, count, ok = _solve_newton(p, start, max_iterations, tolerance, theta0)
    if not ok.all():  # rare: solve those again from the cold start
        redo = (~ok).nonzero().squeeze(-1)
        t2, b2, c2, _ = _solve_newton(p.select(redo), beta0[redo], max_iterations, tolerance)
        theta, beta = theta.index_put((redo,), t2), beta.index_put((redo,), b2)
        count = count.index_put((redo,), count[redo] + c2)
    return theta, beta, count


def _check(p: _Problem, theta: torch.Tensor, beta: torch.Tensor):
    """Weights, KL and the feature error in standardised units of the given features."""
    z, _ = _logits(p, theta, beta)
    w, kl = _kl(z)
    residual = (w[:, None, :] @ p.centred).squeeze(-2)  # Σ w φ − φ̂, (B, d)
    std = torch.where(p.feature_std > 0, p.feature_std, torch.ones_like(p.feature_std))
    error = _max_abs(residual / std)
    return w, kl, error
