"""The scale-free dual objective G, its closed-form derivatives, the weights and their KL,
the solvers' stopping test and the identity check after solving (docs/algorithm.md §2 step 4,
"Numerics" and "Derivatives"). Every solver uses these.

With z = Ā/ν − θ̃ᵀφ and ν = 1/s + e^β (`problem.py`), the objective (g − max A)/s is

    G(θ̃, β) = ν · [ log mean exp(z) + θ̃ᵀφ̂ + ε ] − ε/s,

the weights are w = softmax(z), and at the optimum Σ w φ = φ̂ (= 0 for the centred,
whitened features) and, where the bound is active, KL(w‖uniform) = ε.

Everything the Newton solver needs at a point is in two reductions over the samples (of
all processes, through the problem's `SampleGroup`): the max m of the logits, and the
Gram matrix Σ_i e^(z_i − m) d_i d_iᵀ of the design rows d = [φ, Ā, 1] (`moments`). Its
corner is Σ e^(z − m), so log mean exp(z), the weighted means and covariances, and with
them G, its gradient and Hessian and the KL, follow without another pass over the samples.
"""

from __future__ import annotations

import math

import torch

from pireps_torch.algorithms.dual.problem import Problem, _amax
from pireps_torch.distributed import LOCAL, SampleGroup
from pireps_torch.threads import split_batch


def logits(
    p: Problem, theta: torch.Tensor, beta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """z = Ā/ν − θ̃ᵀφ, shape (B, N), and ν, shape (B,)."""
    nu = 1.0 / p.scale + beta.exp()
    # (1, k)·(k, N) per problem: several times faster than φ θ̃ as a column (problem.prepare)
    z = p.abar / nu[:, None] - (theta[:, None, :] @ p.phi.transpose(-1, -2)).squeeze(-2)
    return z, nu


def logit_coefficients(theta: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
    """c = [−θ̃, 1/ν, 0] (B, k+2) from θ̃ (B, k) and ν (B,): the logits z = Ā/ν − θ̃ᵀφ are
    c·d for the design rows d = [φ, Ā, 1], which `moments` computes from the design columns
    (B, k+2, N) as one vector-matrix product per problem (equal to `logits` up to rounding;
    with the samples contiguous it is a few times faster than from the rows)."""
    return torch.cat([-theta, (1.0 / nu)[:, None], torch.zeros_like(nu)[:, None]], dim=-1)


def temperature(inv_scale: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """ν = 1/s + e^β, shape (B,)."""
    return inv_scale + beta.exp()


# Above this many samples the Gram matrix is summed in tiles of a few problems × TILE_SAMPLES
# samples, so that the weighted columns of a tile (TILE_VALUES values, 2 MB) are still in
# cache when the product reads them, instead of being written to memory and streamed back.
# With the workspace (`problem.Workspace`) this made `solve_dual` at N = 80 000 1.41× faster
# on one process and 1.50× on each of two (docs/performance.md, "The dual at large N"); up to
# TILE_SAMPLES (every default run) it is one product, as before.
TILE_SAMPLES = 4096
TILE_VALUES = 2**18


def tile_shape(batch: int, width: int, num: int, shares: int = 1) -> tuple[int, int, int]:
    """The shape (problems, width, samples) of `moments`' buffer for the weighted columns
    of B = ``batch`` problems of ``num`` samples and ``width`` design columns, with a tile
    for each of ``shares`` threads (`pireps_torch.threads.split_batch`)."""
    if num <= TILE_SAMPLES:
        return batch, width, num
    problems = min(batch, max(1, TILE_VALUES // (width * TILE_SAMPLES)))
    return problems * max(shares, 1), width, TILE_SAMPLES


def moments(
    columns: torch.Tensor,
    z: torch.Tensor,
    group: SampleGroup = LOCAL,
    out: torch.Tensor | None = None,
    exp_out: torch.Tensor | None = None,
    *,
    coefficients: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The max m of the logits z (B, N) and the Gram matrix Σ_i e^(z_i − m) d_i d_iᵀ of the
    design rows d_i, given as columns (B, k+2, N), shape (B, k+2, k+2), both over the
    samples of all processes.

    With ``coefficients`` c (B, k+2) (`logit_coefficients`), ``z`` is a buffer of at least
    B rows of N that `moments` first fills with the logits z = c·d: on one process in the
    shares of the products below, so that the helper threads compute their problems'
    logits too.

    Two reductions through ``group`` (the max, then one sum of the Gram matrix's upper
    triangle, (k+2)(k+3)/2 numbers per problem; the matrix is symmetric). ``out`` and
    ``exp_out`` are buffers that the caller keeps across iterations, for the weighted
    columns (at least `tile_shape`) and for e^(z − m) (at least (B, N)): at large N a fresh
    tensor per iteration costs more in page faults than the arithmetic (the allocator
    returns large blocks to the system when they are freed).

    The products are split by problem between this thread and the run's helper threads
    where it has any (`pireps_torch.threads.split_batch`), so that each problem's product is
    the same bits either way: in shares of at least two problems (with two or more intra-op
    threads MKL splits the product of a batch of one matrix over them, which rounds
    differently; at one thread, as `threads=auto` runs helpers, it does not), and above
    TILE_SAMPLES samples in whole groups of a tile's problems, each thread with a tile of
    its own in ``out`` (`tile_shape` with ``shares``; as many threads share the work as it
    holds tiles).
    """
    batch, width, num = columns.shape
    # The logits of each share with its products: on one process the max is by problem.
    in_shares = coefficients is not None and group.size == 1
    if coefficients is not None:
        z = z[:batch]

    def fill_logits(rows: slice) -> None:  # z = c·d of these problems' samples
        torch.bmm(coefficients[rows, None, :], columns[rows], out=z[rows, None, :])

    if coefficients is not None and not in_shares:  # the max over all processes comes between
        fill_logits(slice(None))
    top = columns.new_empty(batch) if in_shares else group.max(_amax(z))
    e = (torch.empty_like(z) if exp_out is None else exp_out)[:batch]

    def exponentials(rows: slice) -> None:  # e^(z − m) of these problems' samples
        if in_shares:
            fill_logits(rows)
            top[rows] = _amax(z[rows])
        torch.sub(z[rows], top[rows, None], out=e[rows]).exp_()

    problems, _, samples = tile_shape(batch, width, num)
    if out is None:
        out = columns.new_empty(problems, width, samples)
    if num <= TILE_SAMPLES:
        gram = columns.new_empty(batch, width, width)

        def weighted_gram(rows: slice, share: int) -> None:
            exponentials(rows)
            scaled = torch.mul(columns[rows], e[rows, None, :], out=out[rows])
            torch.bmm(scaled, columns[rows].transpose(-1, -2), out=gram[rows])

        split_batch(weighted_gram, batch, columns.numel(), min_rows=2)
    else:
        gram = columns.new_zeros(batch, width, width)

        def tiled_gram(groups: slice, share: int) -> None:
            rows = slice(groups.start * problems, min(groups.stop * problems, batch))
            exponentials(rows)
            own = out[share * problems : (share + 1) * problems]  # this thread's tile
            for first in range(rows.start, rows.stop, problems):
                group_rows = slice(first, min(first + problems, rows.stop))
                for start in range(0, num, samples):
                    cols = slice(start, min(start + samples, num))
                    tile = columns[group_rows, :, cols]
                    scaled = torch.mul(
                        tile,
                        e[group_rows, None, cols],
                        out=own[: tile.shape[0], :, : tile.shape[-1]],
                    )
                    gram[group_rows].baddbmm_(scaled, tile.transpose(-1, -2))

        groups = -(-batch // problems)  # the tiles' groups of problems, as on one thread
        split_batch(tiled_gram, groups, columns.numel(), max_shares=out.shape[0] // problems)
    if group.size > 1:
        gram = sum_symmetric(gram, group)
    return top, gram


def sum_symmetric(gram: torch.Tensor, group: SampleGroup) -> torch.Tensor:
    """Σ over the processes of symmetric matrices (B, m, m), sending the upper triangles."""
    m = gram.shape[-1]
    rows, cols = torch.triu_indices(m, m, device=gram.device)
    total = group.sum(gram[:, rows, cols])
    out = gram.new_empty(gram.shape)
    out[:, rows, cols] = total
    out[:, cols, rows] = total
    return out


def objective_from_moments(
    top: torch.Tensor, gram: torch.Tensor, nu: torch.Tensor, kl_bound: float, num: int
) -> torch.Tensor:
    """G up to a constant from `moments` and ν, shape (B,), for N = num samples."""
    lse = top + torch.log(gram[:, -1, -1])  # log Σ exp(z)
    return nu * (lse - math.log(num) + kl_bound)


def objective_from_logits(z: torch.Tensor, nu: torch.Tensor, kl_bound: float) -> torch.Tensor:
    """G up to a constant from the logits z (B, N) of all samples and ν (B,), shape (B,)."""
    return nu * (torch.logsumexp(z, dim=-1) - math.log(z.shape[-1]) + kl_bound)


def objective(p: Problem, theta: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """G(θ̃, β) up to a constant on one process's samples, shape (B,) (φ̂ = 0 for the
    centred, whitened features)."""
    z, nu = logits(p, theta, beta)
    return objective_from_logits(z, nu, p.kl_bound)


def kl_from_logits(w: torch.Tensor, z: torch.Tensor, lse: torch.Tensor) -> torch.Tensor:
    """KL(w‖uniform) = Σ w z − log mean exp(z) for w = softmax(z), lse = logsumexp(z)."""
    return (w * z).sum(dim=-1) - (lse - math.log(z.shape[-1]))


def weights_and_kl(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights softmax(z) and KL(w‖uniform) = Σ w log(N w), each per problem (one process)."""
    w = torch.softmax(z, dim=-1)
    return w, kl_from_logits(w, z, torch.logsumexp(z, dim=-1))


def identities(
    p: Problem, theta: torch.Tensor, beta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The two identities at (θ̃, β) in whitened units on one process's samples: E_w φ (B, k)
    and KL (B,)."""
    w, kl = weights_and_kl(logits(p, theta, beta)[0])
    return (w[:, None, :] @ p.phi).squeeze(-2), kl


def derivatives(p: Problem, u: torch.Tensor, beta: torch.Tensor, convex: bool = False):
    """`newton_system` at (u, β) on the problem's samples (u = ν θ̃); the exact Hessian
    unless ``convex``.

    Returns:
        grad (B, k+1), hess (B, k+1, k+1), the feature residual E_w φ (B, k) and KL (B,).
    """
    nu = temperature(1.0 / p.scale, beta)
    z, _ = logits(p, u / nu[:, None], beta)
    top, gram = moments(p.augmented().transpose(-1, -2), z, p.group)
    return newton_system(top, gram, u, beta, nu, p.kl_bound, p.count, convex=convex)


def newton_system(
    top: torch.Tensor,
    gram: torch.Tensor,
    u: torch.Tensor,
    beta: torch.Tensor,
    nu: torch.Tensor,
    kl_bound: float,
    num: int,
    *,
    convex: bool,
):
    """Gradient and Hessian of G in (u, β), u = ν θ̃ (z = (Ā − uᵀφ)/ν), from `moments`.

    G is the perspective ν·[log mean exp((Ā − uᵀφ)/ν) + ε] of a convex function, jointly
    convex in (u, ν): ∂G/∂u = −E_w φ, ∂G/∂ν = ε − KL, ∇²G = Cov_w([φ, z]) / ν. With
    ν = 1/s + e^β the β row and column take the factor e^β, and ∂²G/∂β² gains the term
    e^β (ε − KL), negative where KL > ε (far from the solution, e.g. at a cold start).
    ``convex`` drops that term's negative part, so the Hessian stays positive
    semi-definite and every Newton step is a descent direction; the gradient, and so the
    stopping test and the solution, are unchanged.

    Returns:
        grad (B, k+1), hess (B, k+1, k+1), the feature residual E_w φ (B, k) and KL (B,).
    """
    k = u.shape[-1]
    total = gram[:, k + 1, k + 1]  # Σ e^(z − m)
    second = gram[:, : k + 1, :] / total[:, None, None]  # E_w d dᵀ without the last row
    mean = second[:, :, k + 1]  # [E_w φ, E_w Ā]
    cov = second[:, :, : k + 1] - mean[:, :, None] * mean[:, None, :]
    mean_phi = mean[:, :k]
    cov_phi_a, var_a = cov[:, :k, k], cov[:, k, k]
    e = beta.exp()
    lse = top + torch.log(total)
    # KL = E_w z − (lse − log N), E_w z = (E_w Ā − uᵀ E_w φ)/ν
    kl = (mean[:, k] - (u * mean_phi).sum(dim=-1)) / nu - (lse - math.log(num))
    g_nu = kl_bound - kl
    cov_u = (cov[:, :k, :k] @ u[:, :, None]).squeeze(-1)  # Cov_w(φ) u
    cov_phi_z = (cov_phi_a - cov_u) / nu[:, None]  # Cov_w(φ, z)
    var_z = (var_a - 2 * (u * cov_phi_a).sum(dim=-1) + (u * cov_u).sum(dim=-1)) / nu**2
    curvature = e * g_nu
    if convex:
        curvature = curvature.clamp_min(0.0)

    grad = torch.cat([-mean_phi, (e * g_nu)[:, None]], dim=-1)
    hess = cov / nu[:, None, None]  # the uu block is Cov_w φ / ν; the β row and column:
    h_ub = (e / nu)[:, None] * cov_phi_z
    hess[:, :k, k] = h_ub
    hess[:, k, :k] = h_ub
    hess[:, k, k] = e * e * var_z.clamp_min(0.0) / nu + curvature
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


def weights_kl_residual(
    p: Problem, theta: torch.Tensor, beta: torch.Tensor, features: torch.Tensor | None
):
    """The weights w = softmax(z) of this process's samples (B, N_r), KL(w‖uniform) (B,)
    and Σ w φ over all samples (B, d) for ``features`` φ (B, N_r, d), or None.

    Two reductions through the problem's group: the max m of z, then one packed sum of
    Σ e^(z − m), Σ e^(z − m)(z − m) and Σ e^(z − m) φ.
    """
    z, _ = logits(p, theta, beta)
    top = p.group.max(_amax(z))
    shifted = z - top[:, None]
    e = shifted.exp()
    parts = [e.sum(dim=-1, keepdim=True), (e * shifted).sum(dim=-1, keepdim=True)]
    if features is not None:
        parts.append((e[:, None, :] @ features).squeeze(-2))
    sums = p.group.sum(torch.cat(parts, dim=-1))
    total = sums[:, 0]
    # KL = Σ w (z − m) − log Σ e^(z − m) + log N
    kl = sums[:, 1] / total - torch.log(total) + math.log(p.count)
    residual = None if features is None else sums[:, 2:] / total[:, None]
    return e / total[:, None], kl, residual


def check_identities(p: Problem, theta: torch.Tensor, beta: torch.Tensor):
    """Weights, KL and the feature error in standardised units of the given features."""
    w, kl, residual = weights_kl_residual(p, theta, beta, p.centred)  # Σ w φ − φ̂, (B, d)
    std = torch.where(p.feature_std > 0, p.feature_std, torch.ones_like(p.feature_std))
    error = max_abs(residual / std)
    return w, kl, error
