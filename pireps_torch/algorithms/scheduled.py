"""PI-REPS whose sample count N and KL bound ε follow a schedule over the iterations, and
whose time pooling can pool deviations from each step's weighted mean.

Beyond the paper (docs/defaults.md). Each update is the paper's PI-REPS update
(docs/algorithm.md §2, with whatever `PIREPS` options are set) at the iteration's N and ε:
before ``schedule_from`` the initial values (``num_samples``, ``kl_bound``), from
``schedule_to`` on the final ones, linear in between (N rounded to an integer). With both
final values ``None`` and ``centred_pooling`` off it is `PIREPS` exactly. The pooling can
change once, at iteration ``pooling_switch``: from ``time_pooling`` / ``centred_pooling`` to
``time_pooling_final`` / ``centred_pooling_final`` (None: unchanged), e.g. plain pooling early
for its fast learning and an unbiased fit at the end.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import torch

from pireps_torch.algorithms.pireps import (
    PIREPS,
    PIREPSState,
    pool_over_time,
    weighted_ml_update,
)
from pireps_torch.distributed import LOCAL, SampleGroup, broadcast_module_state
from pireps_torch.gaussian import weighted_scatter
from pireps_torch.policies.base import (
    HasExplorationCovariance,
    HasStepMeans,
    Policy,
    require_capability,
)
from pireps_torch.rollout import Trajectories
from pireps_torch.tasks.base import Task
from pireps_torch.validation import (
    ConfigError,
    check_bool,
    check_int_at_least,
    check_positive,
)


@dataclass(frozen=True)
class ScheduledState(PIREPSState):
    """`PIREPSState` and the number of updates done (the iteration of the next is one more).

    Attributes:
        updates: policy updates so far.
    """

    updates: int = 0


class ScheduledPIREPS(PIREPS):
    """PI-REPS with a schedule of N and ε over the iterations.

    Args:
        num_samples_final: N from iteration ``schedule_to`` on (None: ``num_samples`` always).
        kl_bound_final: ε from iteration ``schedule_to`` on (None: ``kl_bound`` always).
        schedule_from: last iteration (1-based) at the initial values.
        schedule_to: first iteration at the final values (≥ ``schedule_from``).
        centred_pooling: with ``time_pooling`` h ≥ 1, pool each neighbouring step's
            deviations from its own weighted means (`pool_over_time_centred`) instead of its
            raw samples, so that the change of the nominal state and control across the 2h+1
            steps does not enter the fitted gains as a spurious feedback.
        time_pooling_final: h from iteration ``pooling_switch`` on (None: ``time_pooling``
            always).
        centred_pooling_final: ``centred_pooling`` from iteration ``pooling_switch`` on
            (None: ``centred_pooling`` always).
        pooling_switch: first iteration (1-based) at the final pooling.
        raw_pooled_covariance: with ``centred_pooling``, refit the exploration covariance
            from the raw pooled samples (`pool_over_time`) around the centred fit's means:
            the covariance then holds the drift across the 2h+1 steps, as plain pooling's
            does (an inflated exploration), while the gains stay centred.
        **pireps: `PIREPS`'s arguments (``num_samples`` and ``kl_bound`` are the initial
            values).
    """

    def __init__(
        self,
        *,
        num_samples_final: int | None = None,
        kl_bound_final: float | None = None,
        schedule_from: int = 1,
        schedule_to: int = 1,
        centred_pooling: bool = False,
        raw_pooled_covariance: bool = False,
        time_pooling_final: int | None = None,
        centred_pooling_final: bool | None = None,
        pooling_switch: int = 1,
        **pireps: Any,
    ) -> None:
        super().__init__(**pireps)
        check_bool("centred_pooling", centred_pooling)
        check_bool("raw_pooled_covariance", raw_pooled_covariance)
        if num_samples_final is not None:
            check_int_at_least("num_samples_final", num_samples_final, 2)
        if kl_bound_final is not None:
            check_positive("kl_bound_final", kl_bound_final)
        if time_pooling_final is not None:
            check_int_at_least("time_pooling_final", time_pooling_final, 0)
        if centred_pooling_final is not None:
            check_bool("centred_pooling_final", centred_pooling_final)
        check_int_at_least("pooling_switch", pooling_switch, 1)
        check_int_at_least("schedule_from", schedule_from, 1)
        check_int_at_least("schedule_to", schedule_to, 1)
        if schedule_to < schedule_from:
            raise ConfigError(
                f"schedule_to must be >= schedule_from ({schedule_from}), got {schedule_to}"
            )
        self.num_samples_final = num_samples_final
        self.kl_bound_final = None if kl_bound_final is None else float(kl_bound_final)
        self.schedule_from, self.schedule_to = schedule_from, schedule_to
        self.centred_pooling = centred_pooling
        self.raw_pooled_covariance = raw_pooled_covariance
        self.time_pooling_final = None if time_pooling_final is None else int(time_pooling_final)
        self.centred_pooling_final = centred_pooling_final
        self.pooling_switch = pooling_switch

    def check_policy(self, policy: Policy) -> None:
        """`PIREPS.check_policy`, and ``raw_pooled_covariance`` needs the step means and the
        exploration covariance (`HasStepMeans`, `HasExplorationCovariance`).

        Raises:
            ConfigError: naming the option and what the policy lacks.
        """
        super().check_policy(policy)
        if self.raw_pooled_covariance:
            for capability in (HasExplorationCovariance, HasStepMeans):
                option = "algorithm.raw_pooled_covariance"
                require_capability(policy, capability, option=option)

    def _progress(self, iteration: int) -> float:
        """0 up to ``schedule_from``, 1 from ``schedule_to`` on, linear in between."""
        if iteration <= self.schedule_from:
            return 0.0
        if iteration >= self.schedule_to:
            return 1.0
        return (iteration - self.schedule_from) / (self.schedule_to - self.schedule_from)

    def kl_bound_at(self, iteration: int) -> float:
        """ε of the update at ``iteration`` (1-based)."""
        if self.kl_bound_final is None:
            return self.kl_bound
        return self.kl_bound + self._progress(iteration) * (self.kl_bound_final - self.kl_bound)

    def rollouts_at(self, iteration: int) -> int:
        """N at ``iteration`` (1-based)."""
        if self.num_samples_final is None:
            return self.num_samples
        n0, n1 = self.num_samples, self.num_samples_final
        return round(n0 + self._progress(iteration) * (n1 - n0))

    def pooling_at(self, iteration: int) -> tuple[int, bool]:
        """h and whether the pooling is centred, at ``iteration`` (1-based)."""
        if iteration < self.pooling_switch:
            return self.time_pooling, self.centred_pooling
        h = self.time_pooling if self.time_pooling_final is None else self.time_pooling_final
        centred = self.centred_pooling_final
        return h, self.centred_pooling if centred is None else centred

    def init_state(self) -> ScheduledState:
        return ScheduledState()

    def update(
        self,
        task: Task,
        policy: Policy,
        trajectories: Trajectories,
        state: ScheduledState,
        *,
        group: SampleGroup = LOCAL,
    ) -> tuple[ScheduledState, dict[str, float]]:
        """`PIREPS.update` at this iteration's ε and pooling; logs ``dual/kl_bound``,
        ``dual/num_samples`` and, with a pooling switch, ``policy/time_pooling`` and
        ``policy/centred_pooling``. ``group``: as `PIREPS.update`'s."""
        iteration = state.updates + 1
        kl_bound, (h, centred) = self.kl_bound_at(iteration), self.pooling_at(iteration)
        initial = self.kl_bound, self.time_pooling, self.centred_pooling
        self.kl_bound, self.time_pooling, self.centred_pooling = kl_bound, h, centred
        try:
            new_state, metrics = super().update(task, policy, trajectories, state, group=group)
        finally:
            self.kl_bound, self.time_pooling, self.centred_pooling = initial
        if self.time_pooling_final is not None or self.centred_pooling_final is not None:
            metrics["policy/time_pooling"] = float(h)
            metrics["policy/centred_pooling"] = float(centred)
        metrics["dual/kl_bound"] = kl_bound
        metrics["dual/num_samples"] = float(trajectories.num_samples)
        return replace(new_state, updates=iteration), metrics

    def fit_policy(
        self,
        task: Task,
        policy: Policy,
        trajectories: Trajectories,
        weights: torch.Tensor,
        *,
        group: SampleGroup = LOCAL,
    ) -> dict[str, float]:
        """`PIREPS.fit_policy`, with ``centred_pooling`` on `pool_over_time_centred` samples."""
        if not (self.centred_pooling and self.time_pooling > 0):
            return super().fit_policy(task, policy, trajectories, weights, group=group)
        start = time.perf_counter()
        fit_metrics = weighted_ml_update(
            task,
            policy,
            trajectories,
            weights,
            time_pooling=self.time_pooling,
            pool_covariance=self.pool_covariance or self.raw_pooled_covariance,
            group=group,
            pooling=pool_over_time_centred,
        )
        if self.raw_pooled_covariance:
            x, u_total = trajectories.states[:-1], trajectories.controls
            raw_x, raw_u, raw_w = pool_over_time(
                x, u_total, weights.to(x.dtype), self.time_pooling, group=group
            )
            residual = raw_u - policy.means(raw_x)
            scatter = group.sum(weighted_scatter(residual, raw_w))
            policy.fit_exploration(scatter, task.noise_cov)
            broadcast_module_state(policy, group)
        fit_metrics["time/fit"] = time.perf_counter() - start
        return fit_metrics


def pool_over_time_centred(
    x: torch.Tensor,
    u_total: torch.Tensor,
    weights: torch.Tensor,
    half_width: int,
    *,
    group: SampleGroup = LOCAL,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`pool_over_time` of each step's deviations from its own weighted means, moved to the
    target step's means.

    Step s enters the set of step t as x_si − x̄_s + x̄_t and ũ_si − ū_s + ū_t
    (x̄_s = Σ_i w_si x_si, ū_s likewise), with `pool_over_time`'s kernel weights. So the
    weighted means of step t's pooled set are step t's own, and its weighted covariances
    are the kernel-weighted average of the steps' own covariances (no term from the change
    of x̄_s, ū_s across the steps).

    Args:
        x: (T, N, n). u_total: (T, N, m). weights: (T, N), rows sum to 1 (over all the
            processes of ``group``).
        group: the processes sharing the samples: the means are over all of them.

    Returns:
        x (T, (2h+1)N, n), u_total (T, (2h+1)N, m), weights (T, (2h+1)N).
    """
    x_mean = group.sum(torch.einsum("tn,tni->ti", weights, x))  # (T, n)
    u_mean = group.sum(torch.einsum("tn,tni->ti", weights, u_total))  # (T, m)
    dx, du, pooled_w = pool_over_time(
        x - x_mean[:, None], u_total - u_mean[:, None], weights, half_width, group=group
    )
    return dx + x_mean[:, None], du + u_mean[:, None], pooled_w
