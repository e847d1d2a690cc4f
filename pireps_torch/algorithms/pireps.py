"""PI-REPS (Gómez et al. 2014): weights from the dual, then weighted maximum likelihood.

docs/algorithm.md §2. One `update` takes a batch of trajectories sampled from the current policy,
computes the values A_t, solves the step-based (one dual per t) or episode-based (one dual on
x_0) problem, and refits the policy to (x_t, ũ_t) with the resulting weights.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch

from pireps_torch.algorithms.base import AlgorithmDefaults
from pireps_torch.algorithms.dual import SOLVERS, DualSolution, Workspace, solve_dual
from pireps_torch.algorithms.features import num_quadratic_features, quadratic_features
from pireps_torch.algorithms.values import path_values
from pireps_torch.distributed import (
    LOCAL,
    SampleGroup,
    broadcast_module_state,
)
from pireps_torch.gaussian import entropy_projection, gaussian_entropy, weighted_scatter
from pireps_torch.policies.base import (
    HasExplorationCovariance,
    HasStepMeans,
    Policy,
    check_fit_accepts_group,
    require_capability,
)
from pireps_torch.rollout import Trajectories
from pireps_torch.tasks.base import Task
from pireps_torch.validation import (
    check_bool,
    check_choice,
    check_int_at_least,
    check_non_negative,
    check_positive,
)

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


class PIREPS(AlgorithmDefaults):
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
        entropy_loss_bound: beyond the paper (docs/beyond.md). None (the paper): off. γ ≥ 0:
            after each fit, the entropy of every step's exploration Gaussian N(0, Σ_t) may
            fall by at most γ nats per update (the bound of MORE, Abdolmaleki et al. 2015),
            met by raising the smallest eigenvalues of Σ_t (`entropy_projection`). Needs a
            policy with an exploration covariance of shape (T, m, m)
            (`HasExplorationCovariance`).
        time_pooling: beyond the paper. 0 (the paper): each step's policy is fitted to its own
            samples. h ≥ 1: the fit at step t also uses the weighted samples of the steps
            t−h … t+h, with triangular kernel weights (h+1−|s−t|), so that a time-varying
            law is fitted from about (h+1) times as many samples, at the price of a bias
            where the law changes within 2h+1 steps.
        pool_covariance: with ``time_pooling``, whether the exploration covariance is pooled
            too (True) or fitted from each step's own weighted samples around the pooled
            mean (False: the pooled residuals also hold the change of the law across the
            2h+1 steps, which inflates the exploration). Needs a policy with
            `HasStepMeans` and `HasExplorationCovariance` (linear-Gaussian, MLP) when False.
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
        entropy_loss_bound: float | None = None,
        time_pooling: int = 0,
        pool_covariance: bool = True,
    ) -> None:
        check_int_at_least("num_samples", num_samples, 2)
        check_positive("kl_bound", kl_bound)
        check_choice("weighting", weighting, WEIGHTINGS)
        check_choice("dual_solver", dual_solver, SOLVERS)
        check_int_at_least("dual_max_iterations", dual_max_iterations, 1)
        check_positive("dual_tolerance", dual_tolerance)
        check_positive("dual_check_tolerance", dual_check_tolerance)
        if entropy_loss_bound is not None:
            check_non_negative("entropy_loss_bound", entropy_loss_bound)
        check_int_at_least("time_pooling", time_pooling, 0)
        check_bool("pool_covariance", pool_covariance)
        self.num_samples, self.kl_bound = num_samples, float(kl_bound)
        self.weighting, self.use_features = weighting, bool(use_features)
        self.dual_solver, self.dual_max_iterations = dual_solver, dual_max_iterations
        self.dual_tolerance, self.dual_check_tolerance = dual_tolerance, dual_check_tolerance
        self.entropy_loss_bound = None if entropy_loss_bound is None else float(entropy_loss_bound)
        self.time_pooling, self.pool_covariance = int(time_pooling), pool_covariance
        # The dual's largest arrays, kept from one iteration to the next (the buffers grow to
        # the largest N asked for): fresh ones cost a page fault per 4 KiB at large N
        # (docs/performance.md, "The dual at large N").
        self._dual_workspace = Workspace()

    def init_state(self) -> PIREPSState:
        return PIREPSState()

    def check_policy(self, policy: Policy) -> None:
        """Refuse a policy that lacks what ``entropy_loss_bound`` or ``pool_covariance=False``
        work on (`require_capability`).

        Raises:
            ConfigError: naming the option and what the policy lacks.
        """
        if self.entropy_loss_bound is not None:
            require_capability(
                policy, HasExplorationCovariance, option="algorithm.entropy_loss_bound"
            )
        if self.time_pooling > 0 and not self.pool_covariance:
            for capability in (HasExplorationCovariance, HasStepMeans):
                require_capability(policy, capability, option="algorithm.pool_covariance=false")

    def weights(
        self,
        trajectories: Trajectories,
        temperature: float,
        state: PIREPSState,
        *,
        group: SampleGroup = LOCAL,
    ) -> tuple[WeightResult, PIREPSState]:
        """Solve the dual(s) for a batch of trajectories (docs/algorithm.md §2 steps 2–4).

        With a ``group``, ``trajectories`` are this process's share of the N samples; the
        dual is solved exactly on all N (`solve_dual` all-reduces its sufficient statistics
        at every Newton iteration) and the weights returned are this process's, normalised
        over all N.
        """
        values = path_values(trajectories, temperature)  # (T, N)
        states = trajectories.states[:-1].to(torch.float64)  # x_0 … x_{T-1}, (T, N, n)
        if self.weighting == "episode":
            values, states = values[:1], states[:1]
        # The raw monomials: `solve_dual` centres and whitens each step's features over the
        # samples of all processes, and the weights do not depend on their affine units, so
        # standardising them first (`state_features`) only cost a pass (docs/algorithm.md §2
        # step 3).
        features = None
        if self.use_features:  # written into the workspace: `solve_dual` centres them there
            shape = (*states.shape[:-1], num_quadratic_features(states.shape[-1]))
            buffer = self._dual_workspace.empty("features", shape, states)
            features = quadratic_features(states, out=buffer)
        solution = solve_dual(
            values,
            features,
            group=group,
            kl_bound=self.kl_bound,
            solver=self.dual_solver,
            max_iterations=self.dual_max_iterations,
            tolerance=self.dual_tolerance,
            check_tolerance=self.dual_check_tolerance,
            overwrite_features=True,  # our own copy
            workspace=self._dual_workspace,
        )
        weights = solution.weights.expand(trajectories.horizon, -1)
        fallbacks = int(solution.fallback.sum())
        if group.size == 1:
            ess = solution.effective_sample_size
        else:  # 1 / Σ w² over the samples of every process
            ess = 1.0 / group.sum((solution.weights**2).sum(dim=-1))
        metrics = {
            "dual/kl_mean": float(solution.kl.mean()),
            "dual/kl_error_max": float(
                (solution.kl - self.kl_bound).abs()[solution.bound_active].max()
            )
            if solution.bound_active.any()
            else 0.0,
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
        self,
        task: Task,
        policy: Policy,
        trajectories: Trajectories,
        state: PIREPSState,
        *,
        group: SampleGroup = LOCAL,
    ) -> tuple[PIREPSState, dict[str, float]]:
        """One PI-REPS policy update, in place on ``policy``; returns the new state and metrics.

        Args:
            group: the processes sharing the batch (`pireps_torch.distributed`):
                ``trajectories`` are this process's share; the dual, the fit and every
                metric are over all N samples, and every process ends with the same policy.

        Raises:
            ConfigError: the policy lacks a capability an option needs (`check_policy`,
                which `check_compatible` runs once before training).
        """
        self.check_policy(policy)
        start = time.perf_counter()
        result, state = self.weights(trajectories, task.temperature, state, group=group)
        dual_time = time.perf_counter() - start
        previous_cov = None
        if self.entropy_loss_bound is not None:
            previous_cov = policy.cov.clone()
        fit_metrics = self.fit_policy(task, policy, trajectories, result.weights, group=group)
        if previous_cov is not None:
            fit_metrics.update(bound_entropy_loss(policy, previous_cov, self.entropy_loss_bound))
            broadcast_module_state(policy, group)
        return state, {**result.metrics, **fit_metrics, "time/dual": dual_time}

    def fit_policy(
        self,
        task: Task,
        policy: Policy,
        trajectories: Trajectories,
        weights: torch.Tensor,
        *,
        group: SampleGroup = LOCAL,
    ) -> dict[str, float]:
        """The weighted maximum-likelihood fit of one update (docs/algorithm.md §2 step 5):
        `weighted_ml_update` with this algorithm's pooling options; returns its metrics."""
        return weighted_ml_update(
            task,
            policy,
            trajectories,
            weights,
            time_pooling=self.time_pooling,
            pool_covariance=self.pool_covariance,
            group=group,
        )


@torch.no_grad()
def bound_entropy_loss(
    policy: HasExplorationCovariance, previous_cov: torch.Tensor, max_loss: float
) -> dict[str, float]:
    """Raise each fitted Σ_t where needed so that H(Σ_t) ≥ H(Σ_t^previous) − γ (in place).

    Args:
        policy: its ``cov`` (T, m, m) is projected.
        previous_cov: the exploration covariances before the fit, (T, m, m).
        max_loss: γ ≥ 0, nats per update and step.

    Returns:
        ``policy/entropy_projected``, the share of steps that were raised, and the mean
        exploration std after the projection.
    """
    cov = policy.cov
    min_entropy = gaussian_entropy(previous_cov) - max_loss  # (T,)
    projected = min_entropy > gaussian_entropy(cov)
    cov.copy_(entropy_projection(cov, min_entropy))
    std = torch.diagonal(cov, dim1=-2, dim2=-1).sqrt()
    return {
        "policy/entropy_projected": float(projected.double().mean()),
        "policy/exploration_std": float(std.mean()),
    }


def pool_over_time(
    x: torch.Tensor,
    u_total: torch.Tensor,
    weights: torch.Tensor,
    half_width: int,
    *,
    group: SampleGroup = LOCAL,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The samples of steps t−h … t+h as one weighted sample set per step t.

    Step s enters the set of step t with its weights times the triangular kernel
    κ = h+1−|s−t| (steps outside 0 … T−1 get κ = 0); each step's pooled weights are
    normalised to sum to 1.

    Args:
        x: (T, N, n). u_total: (T, N, m). weights: (T, N), rows sum to 1.
        group: the processes sharing the samples: each pools its own, the normalisation
            is over all of them.

    Returns:
        x (T, (2h+1)N, n), u_total (T, (2h+1)N, m), weights (T, (2h+1)N).
    """
    horizon = weights.shape[0]
    offsets = torch.arange(-half_width, half_width + 1, device=weights.device)  # (2h+1,)
    source = torch.arange(horizon, device=weights.device)[:, None] + offsets  # (T, 2h+1)
    inside = (source >= 0) & (source < horizon)
    kernel = (half_width + 1 - offsets.abs()).to(weights.dtype) * inside  # (T, 2h+1)
    source = source.clamp(0, horizon - 1)
    pooled_w = (weights[source] * kernel[..., None]).reshape(horizon, -1)
    pooled_w = pooled_w / group.sum(pooled_w.sum(dim=-1, keepdim=True))
    return (
        x[source].reshape(horizon, -1, x.shape[-1]),
        u_total[source].reshape(horizon, -1, u_total.shape[-1]),
        pooled_w,
    )


@torch.no_grad()
def own_step_covariance(
    policy: Policy,
    x: torch.Tensor,
    u_total: torch.Tensor,
    weights: torch.Tensor,
    noise_cov: torch.Tensor,
    *,
    group: SampleGroup = LOCAL,
) -> dict[str, float]:
    """Refit each step's exploration covariance from its own samples, in place:
    Σ_t = Σ_i w_ti r_ti r_tiᵀ − Σ_ε with r = ũ − μ_t(x), floored at the policy's ``min_std``
    (docs/algorithm.md §2 step 5 with the mean already fitted).

    Args:
        policy: with `HasStepMeans` and `HasExplorationCovariance`.
        x: (T, N, n). u_total: (T, N, m). weights: (T, N), rows sum to 1. noise_cov: (m, m).
    """
    residual = u_total - policy.means(x)  # (T, N, m)
    policy.fit_exploration(group.sum(weighted_scatter(residual, weights)), noise_cov)
    return {"exploration_std": float(torch.diagonal(policy.cov, dim1=-2, dim2=-1).sqrt().mean())}


def weighted_ml_update(
    task: Task,
    policy: Policy,
    trajectories: Trajectories,
    weights: torch.Tensor,
    *,
    time_pooling: int = 0,
    pool_covariance: bool = True,
    group: SampleGroup = LOCAL,
    pooling: Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None = None,
) -> dict[str, float]:
    """Refit ``policy`` in place to the pairs (x_t, ũ_t) with weights w_t (docs/algorithm.md §2 step 5).

    The fit every weighting shares: PI-REPS, PI² with feedback and open-loop PI control differ
    only in ``weights`` (and the open-loop policy's K_t ≡ 0).

    Args:
        weights: normalised per step, shape (T, N).
        time_pooling: h; > 0 fits step t to the samples of t−h … t+h (`pool_over_time`).
        pool_covariance: False refits each step's exploration covariance from its own
            samples around the pooled mean (`own_step_covariance`).
        pooling: how steps t−h … t+h are pooled, called as
            ``pooling(x, u_total, weights, h, group=group)``; None: `pool_over_time`.
        group: the processes sharing the samples (each passes its own trajectories and
            weights); the policy's ``fit`` gets it, and process 0's fitted policy is
            broadcast at the end so that every process holds the same bits.

    Raises:
        ConfigError: a group of several processes and a policy whose ``fit`` takes no
            ``group`` keyword (`check_fit_accepts_group`).

    Returns:
        ``policy/…`` metrics of the fit and ``time/fit``.
    """
    start = time.perf_counter()
    dtype = trajectories.states.dtype
    x, u_total, weights = trajectories.states[:-1], trajectories.controls, weights.to(dtype)
    shared = {} if group.size == 1 else {"group": group}  # a user's fit without it: 1 process
    if shared:
        check_fit_accepts_group(policy)
    if time_pooling > 0:
        pooled = (pooling or pool_over_time)(x, u_total, weights, time_pooling, group=group)
        fit_metrics = policy.fit(*pooled, task.noise_cov, **shared)
        if not pool_covariance:
            fit_metrics.update(
                own_step_covariance(policy, x, u_total, weights, task.noise_cov, group=group)
            )
    else:
        fit_metrics = policy.fit(x, u_total, weights, task.noise_cov, **shared)
    broadcast_module_state(policy, group)
    return {
        **{f"policy/{k}": v for k, v in fit_metrics.items()},
        "time/fit": time.perf_counter() - start,
    }
