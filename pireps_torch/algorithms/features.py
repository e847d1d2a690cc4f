"""State features for the dual's baseline θᵀφ(x) (ALGORITHM.md §2 step 3)."""

from __future__ import annotations

import torch


def quadratic_features(x: torch.Tensor) -> torch.Tensor:
    """All linear and quadratic monomials of the state.

    Args:
        x: states, shape (..., n).

    Returns:
        φ(x) = [x_1 … x_n, x_i x_j for i ≤ j], shape (..., n + n(n+1)/2).
    """
    n = x.shape[-1]
    rows, cols = torch.triu_indices(n, n, device=x.device)
    return torch.cat([x, x[..., rows] * x[..., cols]], dim=-1)


def standardize(phi: torch.Tensor, *, rel_tol: float = 1e-12) -> torch.Tensor:
    """Standardise features over the sample dimension; constant features become zero.

    A zero column carries no information and the dual ignores it, which is the same as
    dropping it, but keeps the shapes of all time steps equal so they batch.

    Args:
        phi: features, shape (..., N, d).
        rel_tol: a feature whose std is below ``rel_tol * (1 + |mean|)`` counts as constant.

    Returns:
        Standardised features, shape (..., N, d), batch mean 0 and std 1 (or all 0).
    """
    mean = phi.mean(dim=-2, keepdim=True)
    std = phi.std(dim=-2, keepdim=True, correction=0)
    constant = std <= rel_tol * (1.0 + mean.abs())
    safe_std = torch.where(constant, torch.ones_like(std), std)
    return torch.where(constant, torch.zeros_like(phi), (phi - mean) / safe_std)


def state_features(x: torch.Tensor) -> torch.Tensor:
    """Standardised quadratic features of a batch of states, ready for the dual.

    Args:
        x: states, shape (..., N, n) with the samples along dim -2.

    Returns:
        shape (..., N, n + n(n+1)/2).
    """
    return standardize(quadratic_features(x))
