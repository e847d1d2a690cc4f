"""The LBFGS solver of the dual: torch.optim.LBFGS per problem (docs/algorithm.md §2 step 4)."""

from __future__ import annotations

import torch

from pireps_torch.algorithms.dual.objective import identities, objective, stopping_test
from pireps_torch.algorithms.dual.problem import BETA_MAX, Problem


def solve_lbfgs(p: Problem, beta0: torch.Tensor, max_iterations: int, tol: float):
    """torch.optim.LBFGS with strong-Wolfe line search, one optimiser per problem.

    Each problem gets its own curvature memory and step length (stacking them into one
    optimiser couples them through a single line search, docs/algorithm.md §2). Rounds of LBFGS
    restart from the last iterate until the identities hold or the budget is spent.
    """
    batch, _, k = p.phi.shape
    thetas, betas, counts = [], [], []
    for b in range(batch):
        sub = Problem(
            p.abar[b : b + 1],
            p.scale[b : b + 1],
            p.phi[b : b + 1],
            p.centred[b : b + 1],
            p.feature_std[b : b + 1],
            p.kl_bound,
        )
        params = torch.cat([p.phi.new_zeros(k), beta0[b : b + 1]]).requires_grad_(True)
        optimizer = torch.optim.LBFGS(
            [params],
            lr=1.0,
            max_iter=10,
            history_size=20,
            tolerance_grad=1e-14,
            tolerance_change=1e-16,
            line_search_fn="strong_wolfe",
        )

        def closure(optimizer=optimizer, params=params, sub=sub) -> torch.Tensor:
            optimizer.zero_grad()
            value = objective(sub, params[None, :k], params[None, k]).sum()
            value.backward()
            return value

        used = 0
        while used < max_iterations:
            optimizer.step(closure)
            used = optimizer.state[params]["n_iter"]
            with torch.no_grad():
                beta = torch.maximum(params[k:].clamp(max=BETA_MAX), sub.beta_min)
                mean_phi, kl = identities(sub, params[None, :k], beta)
                if stopping_test(beta, sub.beta_min, sub.kl_bound, mean_phi, kl, tol).all():
                    break
            if optimizer.state[params].get("prev_loss") is None:
                break
        thetas.append(params.detach()[:k])
        betas.append(params.detach()[k].clamp(min=sub.beta_min.item(), max=BETA_MAX))
        counts.append(used)
    return torch.stack(thetas), torch.stack(betas), torch.tensor(counts)
