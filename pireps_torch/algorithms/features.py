"""State features for the dual's baseline θᵀφ(x) (docs/algorithm.md §2 step 3)."""

from __future__ import annotations

import torch


def num_quadratic_features(n: int) -> int:
    """How many features `quadratic_features` makes of n states: n + n(n+1)/2."""
    return n + n * (n + 1) // 2


def quadratic_features(x: torch.Tensor, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """All linear and quadratic monomials of the state.

    Args:
        x: states, shape (..., n).
        out: where to write them, contiguous, of the result's shape and x's dtype and
            device (a buffer kept across iterations: at N = 80 000 a fresh one costs more
            in page faults than the products). None: a new tensor.

    Returns:
        φ(x) = [x_1 … x_n, x_i x_j for i ≤ j], shape (..., n + n(n+1)/2).
    """
    n = x.shape[-1]
    shape = (*x.shape[:-1], num_quadratic_features(n))
    if out is None:
        phi = x.new_empty(shape)
    elif (
        out.shape != shape
        or out.dtype != x.dtype
        or out.device != x.device
        or not out.is_contiguous()
    ):
        raise ValueError(
            f"out must be a contiguous {x.dtype} tensor of shape {shape} on {x.device}, "
            f"got {out.dtype} of shape {tuple(out.shape)} on {out.device}"
        )
    else:
        phi = out
    phi[..., :n] = x
    start = n
    for i in range(n):  # x_i x_j for j >= i, written in place: no (..., d) temporaries
        torch.mul(x[..., i : i + 1], x[..., i:], out=phi[..., start : start + n - i])
        start += n - i
    return phi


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
    return _standardize_(phi.clone(), rel_tol)


def _standardize_(phi: torch.Tensor, rel_tol: float = 1e-12) -> torch.Tensor:
    """`standardize` in place (the features of 70 × 10⁵ states are 0.8 GB: no temporaries)."""
    mean = phi.mean(dim=-2, keepdim=True)
    std = phi.std(dim=-2, keepdim=True, correction=0)
    constant = std <= rel_tol * (1.0 + mean.abs())
    safe_std = torch.where(constant, torch.ones_like(std), std)
    return phi.sub_(mean).div_(safe_std).masked_fill_(constant, 0.0)


def state_features(x: torch.Tensor) -> torch.Tensor:
    """Standardised quadratic features of a batch of states, ready for the dual.

    Args:
        x: states, shape (..., N, n) with the samples along dim -2.

    Returns:
        shape (..., N, n + n(n+1)/2).
    """
    return _standardize_(quadratic_features(x))
