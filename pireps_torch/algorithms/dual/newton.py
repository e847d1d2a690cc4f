"""The batched Levenberg–Marquardt damped Newton solver of the dual (docs/algorithm.md §2 step 4)."""

from __future__ import annotations

import torch

from pireps_torch.algorithms.dual.objective import (
    design_logits,
    newton_system,
    objective_from_logits,
    stopping_test,
)
from pireps_torch.algorithms.dual.problem import BETA_MAX, Problem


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


def solve_newton(
    p: Problem,
    beta0: torch.Tensor,
    max_iterations: int,
    tol: float,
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

    z, nu = design_logits(design, inv_scale, theta, beta)
    value = objective_from_logits(z, nu, p.kl_bound)
    done = torch.zeros(batch, dtype=torch.bool, device=device)
    converged = torch.zeros(batch, dtype=torch.bool, device=device)  # done by the stopping test
    converged_out = converged.clone()
    buffer = torch.empty_like(design)
    for _ in range(max_iterations):
        grad, hess, mean_phi, kl = newton_system(design, theta, beta, nu, z, p.kl_bound, buffer)
        converged = converged | stopping_test(beta, beta_min, p.kl_bound, mean_phi, kl, tol)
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
        new_beta = torch.maximum(torch.clamp(beta + step[:, k], max=BETA_MAX), beta_min)
        new_z, new_nu = design_logits(design, inv_scale, new_theta, new_beta)
        new_value = objective_from_logits(new_z, new_nu, p.kl_bound)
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
