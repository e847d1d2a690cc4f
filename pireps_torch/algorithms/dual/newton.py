"""The batched Levenberg–Marquardt damped Newton solver of the dual (docs/algorithm.md §2 step 4).

Data-parallel: each process holds its share of the samples of every problem; the moments
of each point (`objective.moments`: a max and one packed sum over the samples) are reduced
over all processes, so every process runs the same Newton iteration on the problem of all
N samples. Everything else (the gradient and Hessian, the step, the accept test, the
damping, the stopping test and the compaction of the batch) is computed from those
replicated moments; one broadcast per iteration makes it process 0's bits everywhere, so
the decisions taken from it cannot differ between processes (a linear solve, exp or log
of the same inputs may round differently on different CPUs) and every process calls the
same collectives in the same order.

The iterate is (u, β) with u = ν θ̃, so that z = (Ā − uᵀφ)/ν: G is a perspective function,
jointly convex in (u, ν), and u stays O(1) where θ̃ grows like 1/ν at low temperatures
(`objective.newton_system`). Each step changes β by at most MAX_BETA_STEP.
"""

from __future__ import annotations

import torch

from pireps_torch.algorithms.dual.objective import (
    logit_coefficients,
    moments,
    newton_system,
    objective_from_moments,
    stopping_test,
    temperature,
    tile_shape,
)
from pireps_torch.algorithms.dual.problem import BETA_MAX, Problem, Workspace, empty
from pireps_torch.distributed import SampleGroup
from pireps_torch.threads import helper_threads

# The largest change of the log-temperature β in one Newton step (a factor e^0.5 in η): far
# from the solution the quadratic model in β is poor (the weights change exponentially with
# it). Measured on the 70 step duals of every third iteration of a seeded default run:
# 0.5 gives mean 9.7 / max 34 iterations per problem and almost no rejected steps, against
# 18.8 / 101 without a limit in (θ̃, β); 0.25 and 1 take more.
MAX_BETA_STEP = 0.5

# The longest step after a rejected one, as a fraction of its length (`_backtrack`).
# Measured on the 60 solves (70 step duals each) of a seeded 60-iteration default run:
# 15.8 batch iterations per solve against 19.7 with the damping alone, 8 problems of 4200
# needing 20 or more iterations against 76; 0.3 and 0.7 took 17.5 and 16.5.
BACKTRACK = 0.5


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


def _replicate(group: SampleGroup, flags: list[torch.Tensor], values: list[torch.Tensor]):
    """Process 0's ``flags`` (bool, (B,)) and ``values`` (float64, (B,) or (B, m)) on every
    process, in one broadcast of B × (len(flags) + Σ m) numbers."""
    columns = [f.to(values[0].dtype)[:, None] for f in flags]
    columns += [v if v.ndim == 2 else v[:, None] for v in values]
    packed = group.broadcast(torch.cat(columns, dim=-1))
    out = [column > 0.5 for column in packed[:, : len(flags)].unbind(-1)]
    at = len(flags)
    for v in values:
        width = v.shape[-1] if v.ndim == 2 else 1
        out.append(packed[:, at : at + width] if v.ndim == 2 else packed[:, at])
        at += width
    return out


def solve_newton(
    p: Problem,
    beta0: torch.Tensor,
    max_iterations: int,
    tol: float,
    theta0: torch.Tensor | None = None,
    workspace: Workspace | None = None,
):
    """Levenberg–Marquardt damped Newton, each problem with its own damping and stopping test.

    The batch is compacted as problems converge, so the late iterations of the slowest
    problems do not pay for the finished ones. Each iteration costs one matrix-vector
    product (the trial point's logits) and one weighted Gram matrix of the design rows
    there (`objective.moments`), which gives the trial's objective for the accept test
    and, when the step is accepted, the next iterate's gradient and Hessian. With P > 1
    processes it makes three collective calls: the max of the logits (B numbers), the sum
    of the Gram matrices ((k+2)(k+3)/2 per problem) and the broadcast of the replicated
    state (2k + 9 per problem), for the B problems not yet finished.

    Its largest arrays (the design's column copy, the weighted columns of `moments`, the
    logits and their exponentials) are taken from ``workspace`` when one is given
    (`problem.Workspace`).

    Returns:
        θ̃ (B, k), β (B,), the iterations per problem (B,) and whether each problem met
        the stopping test (B,); False where it stalled or ran out of iterations.
    """
    group, num, kl_bound = p.group, p.count, p.kl_bound
    parallel = group.size > 1
    batch, _, k = p.phi.shape
    device = p.phi.device
    theta_out = p.phi.new_zeros(batch, k)
    beta_out = beta0.clone()
    iterations = torch.zeros(batch, dtype=torch.long, device=device)
    index = torch.arange(batch, device=device)  # the problems still being solved
    # The design rows [φ, Ā, 1] as columns (B, k+2, N), our own copy: the logits and the
    # weighted Gram matrix run several times faster with the samples contiguous, and the
    # compaction can move rows in place.
    rows = p.augmented()
    design = empty(workspace, "columns", (batch, rows.shape[-1], rows.shape[-2]), rows)
    design.copy_(rows.transpose(-1, -2))
    beta_min, inv_scale = p.beta_min, 1.0 / p.scale
    beta = beta0.clone()
    nu = temperature(inv_scale, beta)
    nu_out = nu.clone()
    theta = theta_out.clone() if theta0 is None else theta0 * nu[:, None]  # u = ν θ̃
    damping = p.phi.new_full((batch,), 1e-4)
    # Buffers for the weighted columns, the logits and their exponentials, reused by every
    # iteration (`moments`).
    shares = helper_threads() + 1  # a tile for each thread that sums the Gram matrices
    buffer = empty(workspace, "weighted", tile_shape(*design.shape, shares), design)
    logits_buffer, exp_buffer = empty(workspace, "logits", (2, batch, design.shape[-1]), design)

    coef = logit_coefficients(theta / nu[:, None], nu)
    top, gram = moments(design, logits_buffer, group, buffer, exp_buffer, coefficients=coef)
    value = objective_from_moments(top, gram, nu, kl_bound, num)
    done = torch.zeros(batch, dtype=torch.bool, device=device)
    converged = torch.zeros(batch, dtype=torch.bool, device=device)  # done by the stopping test
    converged_out = converged.clone()
    no = torch.zeros_like(done)
    trial = None  # the last step's point and its moments, to accept or reject
    for _ in range(max_iterations):
        accept = no
        if trial is not None:
            theta, beta, nu, value, damping, accept = _accept(
                trial, theta, beta, nu, value, damping, done, kl_bound, num
            )
            current = _select(accept, trial, top, gram)
        else:
            current = top, gram
        grad, hess, mean_phi, kl = newton_system(
            *current, theta, beta, nu, kl_bound, num, convex=True
        )
        converged = converged | stopping_test(beta, beta_min, kl_bound, mean_phi, kl, tol)
        done = done | converged | (damping > 1e12)
        if not parallel and bool(done.all()):
            top, gram = current
            trial = None
            break
        new_theta, new_beta = _step(grad, hess, theta, beta, beta_min, damping, nu, k)
        if trial is not None:
            new_theta, new_beta = _backtrack(accept, done, trial, theta, beta, new_theta, new_beta)
        new_nu = temperature(inv_scale, new_beta)
        if parallel:  # process 0's state and decisions everywhere
            (
                accept,
                done,
                converged,
                theta,
                beta,
                nu,
                value,
                damping,
                new_theta,
                new_beta,
                new_nu,
            ) = _replicate(
                group,
                [accept, done, converged],
                [theta, beta, nu, value, damping, new_theta, new_beta, new_nu],
            )
            if trial is not None:
                current = _select(accept, trial, top, gram)
        top, gram = current
        trial = None
        if parallel and bool(done.all()):
            break
        iterations.index_add_(0, index, (~done).long())
        if done.sum() * 4 >= done.numel():  # compact: drop the finished problems' rows
            finished = index[done]
            theta_out[finished], beta_out[finished] = theta[done], beta[done]
            nu_out[finished], converged_out[finished] = nu[done], converged[done]
            keep = (~done).nonzero().squeeze(-1)
            design = _drop_rows(design, keep, True)
            index, beta_min, inv_scale = index[keep], beta_min[keep], inv_scale[keep]
            theta, beta, nu, value, damping, new_theta, new_beta, new_nu, top, gram = (
                t[keep]
                for t in (theta, beta, nu, value, damping, new_theta, new_beta, new_nu, top, gram)
            )
            done, converged, no = done[keep], converged[keep], no[keep]
        # the trial point's logits and moments, in one pass of shares (`moments`)
        coef = logit_coefficients(new_theta / new_nu[:, None], new_nu)
        gram_of = moments(design, logits_buffer, group, buffer, exp_buffer, coefficients=coef)
        trial = (new_theta, new_beta, new_nu, *gram_of)
    if trial is not None:  # the budget ran out: the last step is taken if it is accepted
        theta, beta, nu, _, _, _ = _accept(
            trial, theta, beta, nu, value, damping, done, kl_bound, num
        )
        if parallel:
            theta, beta, nu = _replicate(group, [], [theta, beta, nu])
    theta_out[index], beta_out[index], nu_out[index] = theta, beta, nu
    converged_out[index] = converged
    return theta_out / nu_out[:, None], beta_out, iterations, converged_out  # θ̃ = u / ν


def _accept(trial, theta, beta, nu, value, damping, done, kl_bound: float, num: int):
    """The trial point where its objective is no higher (the problems not done), else the
    current one, and the damping lowered or raised accordingly."""
    new_theta, new_beta, new_nu, new_top, new_gram = trial
    new_value = objective_from_moments(new_top, new_gram, new_nu, kl_bound, num)
    accept = ~done & torch.isfinite(new_value) & (new_value <= value + 1e-13 * value.abs())
    theta = torch.where(accept[:, None], new_theta, theta)
    beta = torch.where(accept, new_beta, beta)
    nu = torch.where(accept, new_nu, nu)
    value = torch.where(accept, new_value, value)
    damping = torch.where(accept, (damping / 3).clamp_min(1e-12), damping * 5)
    return theta, beta, nu, value, damping, accept


def _backtrack(accept, done, trial, theta, beta, new_theta, new_beta):
    """The next trial points: where the last trial was rejected (the problems not done), the
    fresh damped Newton step shortened to at most BACKTRACK of the rejected step's length,
    else the fresh step as it is.

    A rejected step is far from the quadratic model (weights that change exponentially
    with β). The damping raised by the rejection alone shortens the next step only a little
    while it is small, so that several rejections in a row, each costing an iteration, were
    needed before a step was short enough; the cap halves the length at every rejection.
    The step keeps the raised damping's direction, which turns towards the scaled gradient
    as the damping grows: along the rejected direction itself a step can stay rejected
    however short (met on a default run: 23 halvings from the cold start, then the stall).
    """
    back = ~accept & ~done
    if not bool(back.any()):  # the usual case: every trial was accepted
        return new_theta, new_beta
    fresh = torch.cat([new_theta - theta, (new_beta - beta)[:, None]], dim=-1)
    rejected = torch.cat([trial[0] - theta, (trial[1] - beta)[:, None]], dim=-1)
    length = torch.linalg.vector_norm(fresh, dim=-1)
    limit = BACKTRACK * torch.linalg.vector_norm(rejected, dim=-1)
    scale = (limit / length.clamp_min(1e-300)).clamp(max=1.0)  # inside the box: β's too
    short = back & (length > limit)
    return (
        torch.where(short[:, None], theta + scale[:, None] * fresh[:, :-1], new_theta),
        torch.where(short, beta + scale * fresh[:, -1], new_beta),
    )


def _select(accept, trial, top, gram):
    """The moments of the accepted points: the trial's where accepted, else the current."""
    return (
        torch.where(accept, trial[3], top),
        torch.where(accept[:, None, None], trial[4], gram),
    )


def _step(grad, hess, u, beta, beta_min, damping, nu, k: int):
    """The damped Newton step from (u, β), at most MAX_BETA_STEP in β, with β projected
    onto [β_min, BETA_MAX]."""
    # At the floor of β with the gradient pushing further down, fix β (projected step).
    pinned = (beta <= beta_min + 1e-9) & (grad[:, k] > 0)
    if bool(pinned.any()):  # rare: the bound η ≥ 0 active
        grad[:, k] = torch.where(pinned, 0.0, grad[:, k])
        hess[:, k, :k] = torch.where(pinned[:, None], 0.0, hess[:, k, :k])
        hess[:, :k, k] = torch.where(pinned[:, None], 0.0, hess[:, :k, k])
        hess[:, k, k] = torch.where(pinned, 1.0, hess[:, k, k])
    # The damping scales with the diagonal (Marquardt), with a floor of 1e-9 of the curvature
    # under uniform weights (whitened φ: Cov = I, so 1/ν in u and e^2β/ν in β), so that it
    # still shortens the step where all weight sits on one sample and the Hessian vanishes.
    e = beta.exp()
    floor = torch.cat([nu.reciprocal()[:, None].expand(-1, k), (e * e / nu)[:, None]], dim=-1)
    diagonal = torch.diagonal(hess, dim1=-2, dim2=-1)
    diag = diagonal.abs()
    diag = torch.maximum(diag + 1e-12 * diag.amax(dim=-1, keepdim=True), 1e-9 * floor) + 1e-300
    diagonal.add_(damping[:, None] * diag)  # hess is this iteration's own
    step = torch.nan_to_num(torch.linalg.solve(hess, -grad), nan=0.0, posinf=0.0, neginf=0.0)
    step = step * (MAX_BETA_STEP / step[:, k].abs().clamp_min(MAX_BETA_STEP))[:, None]
    new_u = u + step[:, :k]
    new_beta = torch.maximum(torch.clamp(beta + step[:, k], max=BETA_MAX), beta_min)
    return new_u, new_beta
