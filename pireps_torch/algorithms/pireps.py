"""PI-REPS (Gómez et al. 2014): weights from the dual, then weighted maximum likelihood.

ALGORITHM.md §2. One `update` takes a batch of trajectories sampled from the current policy,
computes the values A_t, solves the step-based (one dual per t) or episode-based (one dual on
x_0) problem, and refits the policy to (x_t, ũ_t) with the resulting weights.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import torch

from pireps_torch.algorithms.dual import SOLVERS, DualSolution, solve_dual
from pireps_torch.algorithms.features import state_features
from pireps_torch.algorithms.values import path_values
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import Trajectories
from pireps_torch.tasks.base import Task
from pireps_torch.validation import check_choice, check_int_at_least, check_positive

WEIGHTINGS = ("step", "episode")


@dataclass(frozen=True)
class PIREPSState:
    """What PI-REPS carries from one iteration to the next.

    Attributes:
        dual_fallbacks: total number of dual problems that took the fallback so far.
    """

    dual_fallbacks: int = 0


@dataclass(frozen=True)
class WeightResult:
    """Weights for every step and the dual's diagnostics.

    Attributes:
        weights: normalised, shape (T, N).
        solution: the dual solution, (T, N) problems step-based, (1, N) episode-based.
    """

    weights: torch.Tensor
    solution: DualSolution
    metrics: dict[str, float] = field(default_factory=dict)


class PIREPS:
    """Path Integral Relative-Entropy Policy Search.

    Args:
        num_samples: N trajectories per iteration (≥ 2).
        kl_bound: ε, the bound on KL(p‖q) per update (> 0).
        weighting: "step" (one dual per time step, §3.3 of the paper; default) or "episode"
            (one dual on x_0 whose weights fit every step).
        use_features: if False, θ ≡ 0 ("No features" baseline).
        dual_solver: "newton" (batched damped Newton) or "lbfgs" (torch.optim.LBFGS per step).
        dual_max_iterations: iteration budget per dual problem.
        dual_tolerance: the solver's stopping test on the identities.
        dual_check_tolerance: the identity check after each solve; failures take the fallback.
    """

    def __init__(
        self,
        *,
        num_samples: int = 800,
        kl_bound: float = 0.9,
        weighting: str = "step",
        use_features: bool = True,
        dual_solver: str = "newton",
        dual_max_iterations: int = 200,
        dual_tolerance: float = 1e-8,
        dual_check_tolerance: float = 1e-6,
    ) -> None:
        check_int_at_least("num_samples", num_samples, 2)
        check_positive("kl_bound", kl_bound)
        check_choice("weighting", weighting, WEIGHTINGS)
        check_choice("dual_solver", dual_solver, SOLVERS)
        check_int_at_least("dual_max_iterations", dual_max_iterations, 1)
        check_positive("dual_tolerance", dual_tolerance)
        check_positive("dual_check_tolerance", dual_check_tolerance)
        self.num_samples, self.kl_bound = num_samples, float(kl_bound)
        self.weighting, self.use_features = weighting, bool(use_features)
        self.dual_solver, self.dual_max_iterations = dual_solver, dual_max_iterations
        self.dual_tolerance, self.dual_check_tolerance = dual_tolerance, dual_check_tolerance

    def init_state(self) -> PIREPSState:
        return PIREPSState()

    def weights(
        self, trajectories: Trajectories, temperature: float, state: PIREPSState
    ) -> tuple[WeightResult, PIREPSState]:
        """Solve the dual(s) for a batch of trajectories (ALGORITHM.md §2 steps 2–4)."""
        values = path_values(trajectories, temperature)  # (T, N)
        states = trajectories.states[:-1].to(torch.float64)  # x_0 … x_{T-1}, (T, N, n)
        if self.weighting == "episode":
            values, states = values[:1], states[:1]
        features = state_features(states) if self.use_features else None
        solution = solve_dual(
            values, features, kl_bound=self.kl_bound, solver=self.dual_solver,
            max_iterations=self.dual_max_iterations, tolerance=self.dual_tolerance,
            check_tolerance=self.dual_check_tolerance,
        )
        weights = solution.weights.expand(trajectories.horizon, -1)
        fallbacks = int(solution.fallback.sum())
        ess = solution.effective_sample_size
        metrics = {
            "dual/kl_mean": float(solution.kl.mean()),
            "dual/kl_error_max": float((solution.kl - self.kl_bound).abs()[solution.bound_active].max())
            if solution.bound_active.any() else 0.0,
            "dual/feature_error_max": float(solution.feature_error.max()),
            "dual/eta_mean": float(solution.eta.mean()),
            "dual/ess_mean": float(ess.mean()),
            "dual/ess_min": float(ess.min()),
            "dual/iterations_max": float(solution.iterations.max()),
            "dual/fallbacks": float(fallbacks),
            "dual/fallbacks_total": float(state.dual_fallbacks + fallbacks),
        }
        new_state = replace(state, dual_fallbacks=state.dual_fallbacks + fallbacks)
        return WeightResult(weights, solution, metrics), new_state

    def update(
        self, task: Task, policy: Policy, trajectories: Trajectories, state: PIREPSState
    ) -> tuple[PIREPSState, dict[str, float]]:
        """One PI-REPS policy update, in place on ``policy``; returns the new state and metrics."""
        start = time.perf_counter()
        result, state = self.weights(trajectories, task.temperature, state)
        dual_time = time.perf_counter() - start
        fit_metrics = weighted_ml_update(task, policy, trajectories, result.weights)
        return state, {**result.metrics, **fit_metrics, "time/dual": dual_time}


def weighted_ml_update(
    task: Task, policy: Policy, trajectories: Trajectories, weights: torch.Tensor
) -> dict[str, float]:
    """Refit ``policy`` in place to the pairs (x_t, ũ_t) with weights w_t (ALGORITHM.md §2 step 5).

    The fit every weighting shares: PI-REPS, PI² with feedback and open-loop PI control differ
    only in ``weights`` (and the open-loop policy's K_t ≡ 0).

    Args:
        weights: normalised per step, shape (T, N).

    Returns:
        ``policy/…`` metrics of the fit and ``time/fit``.
    """
    start = time.perf_counter()
    dtype = trajectories.states.dtype
    fit_metrics = policy.fit(
        trajectories.states[:-1], trajectories.controls, weights.to(dtype), task.noise_cov
    )
    return {
        **{f"policy/{k}": v for k, v in fit_metrics.items()},
        "time/fit": time.perf_counter() - start,
    }
