"""The scale-free dual objective G, its closed-form derivatives, the weights and their KL,
the solvers' stopping test and the identity check after solving (docs/algorithm.md §2 step 4,
"Numerics" and "Derivatives"). Every solver uses these.

With z = Ā/ν − θ̃ᵀφ and ν = 1/s + e^β (`problem.py`), the objective (g − max A)/s is

    G(θ̃, β) = ν · [ log mean exp(z) + θ̃ᵀφ̂ + ε ] − ε/s,

the weights are w = softmax(z), and at the optimum Σ w φ = φ̂ (= 0 for the centred,
whitened features) and, where the bound is active, KL(w‖uniform) = ε.
"""

from __future__ import annotations

import math

import torch

from pireps_torch.algorithms.dual.problem import Problem


def logits(
    p: Problem, theta: torch.Tensor, beta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """z = Ā/ν − θ̃ᵀφ, shape (B, N), and ν, shape (B,)."""
    nu = 1.0 / p.scale + beta.exp()
    z = p.abar / nu[:, None] - (p.phi @ theta[:, :, None]).squeeze(-1)
    return z, nu


def design_logits(
    design: torch.Tensor, inv_scale: torch.Tensor, theta: torch.Tensor, beta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """`logits` from the design rows [φ, Ā, 1] (B, N, k+2) and 1/s (B,): one matrix-vector
    product per problem, which the Newton solver uses (equal to `logits` up to rounding)."""
    nu = inv_scale + beta.exp()
    coef = torch.cat([-theta, (1.0 / nu)[:, None], torch.zeros_like(nu)[:, None]], dim=-1)
    return (design @ coef[:, :, None]).squeeze(-1), nu  # z = Ā/ν − θ̃ᵀφ, (B, N)


def objective_from_logits(z: torch.Tensor, nu: torch.Tensor, kl_bound: float) -> torch.Tensor:
    """G up to a constant from the logits z (B, N) and ν (B,), shape (B,)."""
    return nu * (torch.logsumexp(z, dim=-1) - math.log(z.shape[-1]) + kl_bound)


def objective(p: Problem, theta: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """G(θ̃, β) up to a constant, shape (B,) (φ̂ = 0 for the centred, whitened features)."""
    z, nu = logits(p, theta, beta)
    return objective_from_logits(z, nu, p.kl_bound)


def kl_from_logits(w: torch.Tensor, z: torch.Tensor, lse: torch.Tensor) -> torch.Tensor:
    """KL(w‖uniform) = Σ w z − log mean exp(z) for w = softmax(z), lse = logsumexp(z)."""
    return (w * z).sum(dim=-1) - (lse - math.log(z.shape[-1]))


def weights_and_kl(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights softmax(z) and KL(w‖uniform) = Σ w log(N w), each per problem."""
    w = torch.softmax(z, dim=-1)
    return w, kl_from_logits(w, z, torch.logsumexp(z, dim=-1))


def identities(
    p: Problem, theta: torch.Tensor, beta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The two identities at (θ̃, β) in whitened units: E_w φ (B, k) and KL (B,)."""
    w, kl = weights_and_kl(logits(p, theta, beta)[0])
    return (w[:, None, :] @ p.phi).squeeze(-2), kl


def derivatives(p: Problem, theta: torch.Tensor, beta: torch.Tensor):
    """Closed-form gradient and Hessian of G in (θ̃, β) (docs/algorithm.md §2 "Derivatives").

    Returns:
        grad (B, k+1), hess (B, k+1, k+1), the feature residual E_w φ (B, k) and KL (B,).
    """
    z, nu = logits(p, theta, beta)
    return newton_system(p.augmented(), theta, beta, nu, z, p.kl_bound)


def newton_system(
    design: torch.Tensor,
    theta: torch.Tensor,
    beta: torch.Tensor,
    nu: torch.Tensor,
    z: torch.Tensor,
    kl_bound: float,
    out: torch.Tensor | None = None,
):
    """Gradient and Hessian of G from the logits z (B, N) and the design rows [φ, Ā, 1].

    The weighted Gram matrix Σ_i w_i d_i d_iᵀ of the rows d = [φ, Ā, 1] holds E_w φ, E_w Ā,
    E_w φφᵀ, E_w φĀ and E_w Ā² at once: one elementwise pass and one batched matmul.
    """
    k = theta.shape[-1]
    lse = torch.logsumexp(z, dim=-1)
    w = torch.exp(z - lse[:, None])  # softmax(z)
    kl = kl_from_logits(w, z, lse)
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


def max_abs(x: torch.Tensor) -> torch.Tensor:
    """max |x| over the last dimension, 0 where it is empty; shape x.shape[:-1]."""
    if x.shape[-1] == 0:
        return x.new_zeros(x.shape[:-1])
    return x.abs().amax(dim=-1)


def stopping_test(beta, beta_min, kl_bound: float, mean_phi, kl, tol: float) -> torch.Tensor:
    feat_ok = max_abs(mean_phi) <= tol
    at_floor = beta <= beta_min + 1e-9
    kl_ok = torch.where(at_floor, kl <= kl_bound + tol, (kl - kl_bound).abs() <= tol)
    return feat_ok & kl_ok


def check_identities(p: Problem, theta: torch.Tensor, beta: torch.Tensor):
    """Weights, KL and the feature error in standardised units of the given features."""
    z, _ = logits(p, theta, beta)
    w, kl = weights_and_kl(z)
    residual = (w[:, None, :] @ p.centred).squeeze(-2)  # Σ w φ − φ̂, (B, d)
    std = torch.where(p.feature_std > 0, p.feature_std, torch.ones_like(p.feature_std))
    error = max_abs(residual / std)
    return w, kl, error
