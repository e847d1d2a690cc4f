"""`solve_dual`: the arguments checked, the problems prepared and solved in blocks, large N
warm-started from a subsample, failures given the fallback weights (docs/algorithm.md §2 step 4)."""

from __future__ import annotations

import logging
from dataclasses import fields

import torch

from pireps_torch.algorithms.dual.lbfgs import solve_lbfgs
from pireps_torch.algorithms.dual.newton import _replicate, solve_newton
from pireps_torch.algorithms.dual.objective import check_identities, weights_kl_residual
from pireps_torch.algorithms.dual.problem import (
    BETA_MAX,
    DualSolution,
    Problem,
    Shares,
    Workspace,
    all_finite,
    prepare,
    validate,
)
from pireps_torch.distributed import LOCAL, SampleGroup
from pireps_torch.validation import (
    check_bool,
    check_choice,
    check_positive,
    check_positive_int,
)

# The package's name, where solve_dual's warnings always came from.
log = logging.getLogger("pireps_torch.algorithms.dual")

SOLVERS = ("newton", "lbfgs")

# η below this counts as zero: the KL bound is inactive (the temperature is 1 to 1e-8).
_INACTIVE_ETA = 1e-8


# The batched Newton solver takes the problems in groups of about this many values (B × N).
GROUP_ELEMENTS = 2**18

# The same for a process of a data-parallel run, whose blocks each cost round trips.
PARALLEL_GROUP_ELEMENTS = 2**22


# From this many samples on, Newton first solves each problem on an evenly strided subset of
# SUBSAMPLE samples, in the full problem's own scale-free coordinates, and starts the full
# solve there: a few full-size iterations instead of 30-50 (the iteration count grows with
# N, docs/performance.md). Smaller N (every default run) is solved exactly as before.
SUBSAMPLE_FROM = 32_768


SUBSAMPLE = 8_192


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
    group: SampleGroup = LOCAL,
    workspace: Workspace | None = None,
) -> DualSolution:
    """Solve B independent PI-REPS duals and return their weights (docs/algorithm.md §2 step 4).

    Data-parallel with a ``group`` of P processes: each passes its own share of the N
    samples of every problem (shares may differ in size; rank order is sample order) and
    gets its share of the weights of the dual of all N samples, which is solved exactly:
    every sum and max over the samples goes through ``group`` (docs/dual_parallel.md).

    Args:
        values: A, shape (B, N_r): path values (rewards/λ minus log-ratio to come) of this
            process's N_r samples (all N with the default ``group``).
        features: φ, shape (B, N_r, d), or None for the "no features" variant (θ ≡ 0).
        kl_bound: ε > 0.
        solver: "newton" (batched damped Newton, closed-form Hessian) or "lbfgs"
            (torch.optim.LBFGS per problem, strong Wolfe; one process only).
        max_iterations: iteration budget per problem.
        tolerance: the solver's stopping test on both identities (whitened feature units).
        check_tolerance: the identity check after solving; a problem that fails it (or is
            not finite) takes the fallback weights (θ = 0, η from a 1-D search).
        overwrite_features: let the solver centre ``features`` in place (float64 features
            are then left centred: their mean over the samples subtracted). Saves a copy
            of the largest input, 0.8 GB at 70 × 10⁵ × 14; the result is the same.
        group: the processes that share the samples (`pireps_torch.distributed`); every
            process must call solve_dual with the same B, d and arguments.
        workspace: memory for the largest arrays of the solve (`problem.Workspace`), kept
            by a caller that solves problems of the same size again (PI-REPS keeps one
            across iterations), so that they are not paged in afresh every time. None: a
            workspace for this call, shared by its blocks and freed when it returns.

    Returns:
        A `DualSolution` (all float64): weights (B, N_r), this process's slice of the
        weights normalised over all N samples; everything else (B,) is the global
        problem's and the same on every process.
    """
    check_choice("solver", solver, SOLVERS)
    check_positive("kl_bound", kl_bound)
    check_positive_int("max_iterations", max_iterations)
    check_positive("tolerance", tolerance)
    check_positive("check_tolerance", check_tolerance)
    check_bool("overwrite_features", overwrite_features)
    if solver == "lbfgs" and group.size > 1:
        raise ValueError(
            f"dual_solver='lbfgs' runs one optimiser per problem on one process; with a "
            f"SampleGroup of {group.size} processes use dual_solver='newton', which solves "
            f"the dual of all samples exactly"
        )
    values, features, shares = validate(values, features, kl_bound, group)
    batch = values.shape[0]
    # Prepared and solved in blocks of about GROUP_ELEMENTS values (all 70 steps at once
    # at N = 800): at large N a block's design rows (~25 MB) stay in cache and their memory
    # is reused from block to block, where one design for all problems (0.9 GB at 70 × 10⁵)
    # would be paged in fresh and streamed from DRAM in every pass. The blocks follow the
    # largest share, so every process makes the same ones. Across processes every block
    # costs its own round trips (3 per Newton iteration, latency-bound), so there the
    # budget is PARALLEL_GROUP_ELEMENTS per process: one block up to 70 × 60 000 a share.
    budget = GROUP_ELEMENTS if group.size == 1 else PARALLEL_GROUP_ELEMENTS
    size = max(1, budget // max(shares.largest, 1))
    workspace = Workspace() if workspace is None else workspace  # reused from block to block
    blocks = [
        _solve_block(
            values[i : i + size],
            features[i : i + size],
            kl_bound,
            solver,
            max_iterations,
            tolerance,
            check_tolerance,
            overwrite_features,
            group,
            shares,
            workspace,
        )
        for i in range(0, batch, size)
    ]
    solution = DualSolution(
        *(torch.cat([getattr(b, f.name) for b in blocks]) for f in fields(DualSolution))
    )
    if solution.fallback.any() and group.rank == 0:
        log.warning(
            "dual: %d of %d problems failed the identity check; using the θ = 0 fallback",
            int(solution.fallback.sum()),
            batch,
        )
    return solution


def _solve_block(
    values: torch.Tensor,
    features: torch.Tensor,
    kl_bound: float,
    solver: str,
    max_iterations: int,
    tolerance: float,
    check_tolerance: float,
    overwrite: bool,
    group: SampleGroup = LOCAL,
    shares: Shares | None = None,
    workspace: Workspace | None = None,
) -> DualSolution:
    """`solve_dual` for one block of problems, from checked inputs, without logging; its
    largest arrays in ``workspace`` (`problem.Workspace`) when one is given."""
    shares = shares or Shares(values.shape[-1], 0, values.shape[-1])
    num = shares.num_samples if group.size > 1 else None
    p = prepare(values, features, kl_bound, overwrite, group, num, workspace)
    batch = p.abar.shape[0]
    # Start every problem at β = 0: a temperature of one std of the residual values, where
    # the weights are smooth and the Hessian well conditioned. (Warm starts from the last
    # iteration were measured to hurt: a slightly too cold start puts all weight on a few
    # samples, where Cov_w(φ) is singular and the problem is nearly flat.)
    beta0 = p.phi.new_zeros(batch)

    zeros = p.phi.new_zeros(batch, p.phi.shape[-1])
    if p.phi.shape[-1] == 0:
        beta = solve_temperature(p)
        theta, iterations = zeros, torch.zeros(batch, dtype=torch.long, device=zeros.device)
    elif solver == "newton":
        theta, beta, iterations = _solve_warm_started(
            p, beta0, max_iterations, tolerance, shares.offset, workspace
        )
    else:
        theta, beta, iterations = solve_lbfgs(p, beta0, max_iterations, tolerance)

    weights, kl, feature_error = check_identities(p, theta, beta)
    active = beta > p.beta_min + 1e-9
    ok = all_finite(weights) & (feature_error <= check_tolerance)
    ok &= torch.where(
        active, (kl - kl_bound).abs() <= check_tolerance, kl <= kl_bound + check_tolerance
    )
    if group.size > 1:  # one decision for all processes (a local weight may be Inf alone)
        ok = group.max((~ok).to(torch.float64)) == 0
    fallback = ~ok
    if fallback.any():
        # The 1-D search runs on the failed problems only: they are rare.
        failed = fallback.nonzero().squeeze(-1)
        theta = torch.where(fallback[:, None], zeros, theta)
        beta = beta.index_put((failed,), solve_temperature(p.select(failed)))
        weights, kl, feature_error = check_identities(p, theta, beta)
        active = beta > p.beta_min + 1e-9
    # s e^β overflows only for values of magnitude ~1e308; η then saturates at the largest
    # float64 (β, `log_temperature`, stays exact).
    eta = (p.scale * beta.exp()).clamp(max=torch.finfo(torch.float64).max)
    eta = torch.where(active & (eta > _INACTIVE_ETA), eta, torch.zeros_like(eta))
    if group.size > 1:  # the diagnostics as process 0 has them, bit for bit
        active, eta, kl, feature_error, beta = _replicate(
            group, [active], [eta, kl, feature_error, beta]
        )
    return DualSolution(weights, eta, kl, feature_error, iterations, fallback, active, beta)


def _solve_warm_started(
    p: Problem,
    beta0: torch.Tensor,
    max_iterations: int,
    tolerance: float,
    offset: int = 0,
    workspace: Workspace | None = None,
):
    """Newton on one block of problems (`solve_dual` passes about GROUP_ELEMENTS values at
    a time, so an iteration's (problems × N) temporaries stay in cache at large N).

    From SUBSAMPLE_FROM samples on, every problem is first solved on an evenly strided
    subset (`Problem.samples`; of all N samples, each process taking the ones in its share,
    which starts at global index ``offset``) and the full solve starts there; a problem the
    warm start leaves unconverged is solved again cold.
    """
    num = p.count
    if num < SUBSAMPLE_FROM:
        theta, beta, count, _ = solve_newton(
            p, beta0, max_iterations, tolerance, workspace=workspace
        )
        return theta, beta, count
    stride = num // SUBSAMPLE
    first = -offset % stride  # the first multiple of the stride in this process's share
    subset = torch.arange(first, p.abar.shape[1], stride, device=p.abar.device)
    sub = p.samples(subset, -(-num // stride) if p.group.size > 1 else None)
    theta0, start, _, _ = solve_newton(sub, beta0, max_iterations, tolerance, workspace=workspace)
    theta, beta, count, ok = solve_newton(p, start, max_iterations, tolerance, theta0, workspace)
    if not ok.all():  # rare: solve those again from the cold start
        redo = (~ok).nonzero().squeeze(-1)
        t2, b2, c2, _ = solve_newton(
            p.select(redo), beta0[redo], max_iterations, tolerance, workspace=workspace
        )
        theta, beta = theta.index_put((redo,), t2), beta.index_put((redo,), b2)
        count = count.index_put((redo,), count[redo] + c2)
    return theta, beta, count


def solve_temperature(p: Problem, iterations: int = 80) -> torch.Tensor:
    """β with KL(softmax(Ā/ν)) = ε at θ = 0 by bisection (the "no features" dual).

    Always feasible: KL falls monotonically from its value at η = 0 to 0 as ν grows; where
    even η = 0 stays within the bound, η = 0 (β at its floor) is the solution.
    """
    lo = p.beta_min.clone()
    hi = torch.full_like(lo, BETA_MAX)
    zeros = p.phi.new_zeros(p.phi.shape[0], p.phi.shape[-1])
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        _, kl, _ = weights_kl_residual(p, zeros, mid, None)
        too_greedy = kl > p.kl_bound
        lo = torch.where(too_greedy, mid, lo)
        hi = torch.where(too_greedy, hi, mid)
    _, kl_floor, _ = weights_kl_residual(p, zeros, p.beta_min, None)
    beta = torch.where(kl_floor <= p.kl_bound, p.beta_min, hi)
    if p.group.size > 1:
        beta = p.group.broadcast(beta)
    return beta
