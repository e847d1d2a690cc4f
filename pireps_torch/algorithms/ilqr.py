"""iLQR on a task's own differentiable model and reward: a time-varying linear feedback law.

The problem is the deterministic part of the path-integral control problem of
docs/algorithm.md §1: minimise

    C(u) = − Σ_{t=0}^{T} r_t(x_t) + Σ_{t=0}^{T−1} ½ u_tᵀ R u_t,   R = λ Σ_ε⁻¹,

along x_{t+1} = F_t(x_t, u_t) from the mean initial state, with the commands kept inside
the task's torque limits (the control cost of a deterministic policy, with the task's λ and
Σ_ε). `ILQR.solve` linearises ``task.dynamics.step`` and quadratises ``task.reward`` by
autograd, runs the Riccati backward pass with a box-constrained step (clamped controls get
no feedback), a backtracking line search and Levenberg–Marquardt regularisation of Q_uu,
and returns the law u_t = ū_t + K_t (x − x̄_t), i.e. offset k_t = ū_t − K_t x̄_t and gain
K_t, the parameters of a `LinearGaussianPolicy`. `ilqr_policy` builds that policy for a
config (``policy=linear_gaussian_ilqr``); PI-REPS then refines it. `tracking_law` and
`tracking_policy` give instead the time-varying LQR that tracks a given nominal trajectory.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from pireps_torch.describe import SelfDescribing, describe, rebuild
from pireps_torch.policies.linear_gaussian import LinearGaussianPolicy
from pireps_torch.validation import (
    check_int_at_least,
    check_non_negative,
    check_positive,
    check_positive_int,
)

if TYPE_CHECKING:
    from pireps_torch.dynamics import Dynamics
    from pireps_torch.tasks.base import Task


class NotDifferentiableError(TypeError):
    """A task's dynamics or reward gives no autograd derivatives (e.g. a MuJoCo simulation)."""


@dataclass(frozen=True)
class ILQRSolution:
    """The result of `ILQR.solve`.

    Attributes:
        states: x̄_0 … x̄_T of the nominal trajectory, (T+1, n).
        controls: ū_0 … ū_{T−1}, (T, m), inside the torque limits.
        offset: k_t = ū_t − K_t x̄_t, (T, m).
        gain: K_t, (T, m, n).
        costs: C after each accepted iteration, the initial controls' first.
        iterations: backward passes run.
        converged: the relative decrease fell below the tolerance.
    """

    states: torch.Tensor
    controls: torch.Tensor
    offset: torch.Tensor
    gain: torch.Tensor
    costs: list[float]
    iterations: int
    converged: bool


def _float_dtype(x: torch.Tensor) -> None:
    if not x.is_floating_point():
        raise TypeError(f"expected a floating-point tensor, got dtype {x.dtype}")


def linearise_dynamics(
    dynamics: Dynamics, states: torch.Tensor, controls: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A_t = ∂F_t/∂x, B_t = ∂F_t/∂u at (x_t, u_t) for t = 0 … T−1, by autograd.

    All T steps go through ``dynamics.step`` as one batch (the step is time-invariant across
    the batch: ``t`` is passed as 0 and must not matter; a time-varying system is linearised
    step by step instead when it defines ``time_varying = True``).

    Shapes:
        states (T, n), controls (T, m) → A (T, n, n), B (T, n, m), in float64.

    Raises:
        ValueError: wrong shapes. NotDifferentiableError: the step gives no gradient.
    """
    n, m = dynamics.state_dim, dynamics.action_dim
    if states.ndim != 2 or states.shape[-1] != n:
        raise ValueError(f"states must have shape (T, n={n}), got {tuple(states.shape)}")
    if controls.shape != (states.shape[0], m):
        raise ValueError(
            f"controls must have shape (T={states.shape[0]}, m={m}), got {tuple(controls.shape)}"
        )
    _float_dtype(states)
    with torch.enable_grad():
        x = states.detach().clone().requires_grad_(True)
        u = controls.detach().clone().requires_grad_(True)
        if getattr(dynamics, "time_varying", False):
            nxt = torch.cat([dynamics.step(t, x[t : t + 1], u[t : t + 1]) for t in range(len(x))])
        else:
            nxt = dynamics.step(0, x, u)
        if not nxt.requires_grad:
            raise NotDifferentiableError(
                f"{type(dynamics).__name__}.step gives no autograd graph (its output does not "
                "require grad), so it cannot be linearised; iLQR needs a torch-native "
                "differentiable model such as NLinkPendulum"
            )
        rows_a, rows_b = [], []
        for i in range(n):
            ga, gb = torch.autograd.grad(
                nxt[:, i].sum(), (x, u), retain_graph=i < n - 1, allow_unused=True
            )
            rows_a.append(torch.zeros_like(x) if ga is None else ga)
            rows_b.append(torch.zeros_like(u) if gb is None else gb)
    a = torch.stack(rows_a, dim=1).to(torch.float64)
    b = torch.stack(rows_b, dim=1).to(torch.float64)
    return a, b


def step_rewards(task: Task, states: torch.Tensor, *, lead: int = 0) -> torch.Tensor:
    """r_{min(t+lead, T)}(x_t) for t = 0 … T: the task's rewards, each step's taken ``lead``
    steps later (lead 0: ``task.reward`` itself), states (B, T+1, n) → (B, T+1).

    With a lead, each x_t is scored as a constant trajectory at step min(t + lead, T), which
    the per-step rewards r_t(x_t) of the `Task` protocol allow.
    """
    if lead == 0:
        return task.reward(states.transpose(0, 1)).transpose(0, 1)
    batch, steps, n = states.shape
    constant = states.reshape(1, batch * steps, n).expand(steps, -1, -1)
    rewards = task.reward(constant).reshape(steps, batch, steps)  # [scored at k, b, t]
    k = torch.clamp(torch.arange(steps, device=states.device) + lead, max=steps - 1)
    return rewards[k, :, torch.arange(steps, device=states.device)].T


def quadratise_reward(
    task: Task, states: torch.Tensor, *, lead: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient and Hessian of Σ_t r_t(x_t) per step, by autograd on ``task.reward``.

    The reward is a sum of per-step terms r_t(x_t) (the `Task` protocol), so its Hessian is
    block diagonal; n backward passes give every block. With ``lead``, each step's reward
    is the task's ``lead`` steps later (`step_rewards`).

    Shapes:
        states (T+1, n) → gradient (T+1, n), Hessian (T+1, n, n), in float64.

    Raises:
        ValueError: wrong shape. NotDifferentiableError: the reward gives no gradient.
    """
    n = task.state_dim
    if states.ndim != 2 or states.shape != (task.horizon + 1, n):
        raise ValueError(
            f"states must have shape (T+1={task.horizon + 1}, n={n}), got {tuple(states.shape)}"
        )
    with torch.enable_grad():
        x = states.detach().clone().requires_grad_(True)
        total = step_rewards(task, x[None], lead=lead).sum()
        if not total.requires_grad:
            raise NotDifferentiableError(
                f"{type(task).__name__}.reward gives no autograd graph, so it cannot be "
                "quadratised; iLQR needs a reward written in differentiable torch ops"
            )
        (grad,) = torch.autograd.grad(total, x, create_graph=True)
        hess = torch.zeros(*x.shape, n, dtype=torch.float64, device=x.device)
        if grad.requires_grad:
            for i in range(n):
                (col,) = torch.autograd.grad(
                    grad[:, i].sum(), x, retain_graph=i < n - 1, allow_unused=True
                )
                if col is not None:
                    hess[:, i, :] = col
    hess = 0.5 * (hess + hess.mT)
    return grad.detach().to(torch.float64), hess


def control_cost_matrix(task: Task) -> torch.Tensor:
    """R = λ Σ_ε⁻¹, the control cost of a deterministic policy (docs/algorithm.md §1), (m, m)."""
    cov = task.noise_cov.to(torch.float64)
    return task.temperature * torch.linalg.inv(cov)


def _limits(task: Task) -> torch.Tensor | None:
    """The command limit the system applies, (m,) float64, or None."""
    limit = task.torque_limit if task.clip_command else task.dynamics.torque_limit
    return None if limit is None else limit.to(torch.float64)


def uncompiled(task: Task) -> Task:
    """``task`` itself, or for a task built with ``compile=True`` the same task without it
    (iLQR steps one or a few states at a time, where compiling only costs)."""
    if not getattr(getattr(task, "dynamics", None), "compile", False):
        return task
    description = describe(task)
    if description.get("kwargs", {}).get("compile") is not True:
        return task
    return rebuild(description, allowed=(type(task),), compile=False)


class ILQR(SelfDescribing):
    """Box-constrained iLQR on a task's model and reward (module docstring).

    Args:
        iterations: the most backward passes.
        tolerance: stop when the relative cost decrease of an accepted step is below it.
        regularisation: the smallest nonzero μ added to Q_uu's diagonal (× R's mean diagonal);
            μ starts at 0, grows ×10 (from this) when Q_uu is not positive definite or no
            step lowers the cost, and shrinks ÷10 (to 0) after each full step.
        max_regularisation: give up (return the last accepted law) above this μ.
        line_search: step sizes α = 1, ½, ¼, … tried, this many at most.
        initial_samples: x̄_0 is the mean of this many draws of ``task.initial_state``.
        seed: of those draws.
        reward_lead: score x_t by the task's reward of step min(t + lead, T) (`step_rewards`):
            for a task rewarded at its last steps, reach that state ``lead`` steps earlier and
            hold it (0: the task's own cost).
    """

    def __init__(
        self,
        *,
        iterations: int = 200,
        tolerance: float = 1e-7,
        regularisation: float = 1e-6,
        max_regularisation: float = 1e8,
        line_search: int = 12,
        initial_samples: int = 4096,
        seed: int = 0,
        reward_lead: int = 0,
    ) -> None:
        check_positive_int("iterations", iterations)
        check_non_negative("tolerance", tolerance)
        check_positive("regularisation", regularisation)
        check_positive("max_regularisation", max_regularisation)
        check_positive_int("line_search", line_search)
        check_positive_int("initial_samples", initial_samples)
        check_int_at_least("seed", seed, 0)
        check_int_at_least("reward_lead", reward_lead, 0)
        self.reward_lead = reward_lead
        self.iterations, self.tolerance = iterations, float(tolerance)
        self.regularisation, self.max_regularisation = (
            float(regularisation),
            float(max_regularisation),
        )
        self.line_search, self.initial_samples, self.seed = line_search, initial_samples, seed

    # -- pieces ---------------------------------------------------------------------------
    def mean_initial_state(self, task: Task) -> torch.Tensor:
        """x̄_0: the mean of ``initial_samples`` draws of the task's x_0, (n,)."""
        gen = torch.Generator(device=task.noise_cov.device).manual_seed(self.seed)
        return task.initial_state(self.initial_samples, gen).mean(0)

    @staticmethod
    def simulate(
        task: Task,
        x0: torch.Tensor,
        controls: torch.Tensor,
        *,
        nominal: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
        alphas: torch.Tensor | None = None,
        limit: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Roll out the commands, or with ``nominal`` = (x̄, ū, k, K) the laws
        ū + α k + K (x − x̄) for every α of ``alphas`` (B,) at once, clamped to ±limit.

        Shapes:
            x0 (n,), controls (T, m) → states (B, T+1, n), controls (B, T, m) (B = 1 without
            ``nominal``).
        """
        dtype = x0.dtype
        batch = 1 if nominal is None or alphas is None else alphas.shape[0]
        x = x0.expand(batch, -1)
        xs, us = [x], []
        for t in range(task.horizon):
            if nominal is None:
                u = controls[t].expand(batch, -1)
            else:
                xb, ub, k, gain = nominal
                a = alphas[:, None] if alphas is not None else 1.0
                u = ub[t] + a * k[t] + (x.to(torch.float64) - xb[t]) @ gain[t].T
                if limit is not None:
                    u = torch.maximum(torch.minimum(u, limit), -limit)
            us.append(u.to(torch.float64))
            x = task.dynamics.step(t, x, u.to(dtype))
            xs.append(x)
        return torch.stack(xs, 1), torch.stack(us, 1)

    @staticmethod
    def cost(
        task: Task,
        states: torch.Tensor,
        controls: torch.Tensor,
        r: torch.Tensor,
        *,
        lead: int = 0,
    ) -> torch.Tensor:
        """C = −Σ r_t(x_t) + Σ ½ u_tᵀ R u_t (rewards `step_rewards` with ``lead``), states
        (B, T+1, n), controls (B, T, m) → (B,)."""
        reward = step_rewards(task, states, lead=lead).sum(1).to(torch.float64)
        control = 0.5 * torch.einsum("bti,ij,btj->b", controls, r, controls)
        return control - reward

    def expansion(
        self, task: Task, states: torch.Tensor, controls: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The cost's expansion along a trajectory, as `backward_pass` takes it: the state
        cost's gradient ``lx`` and Hessian ``lxx`` (of −r_t, `quadratise_reward`) and the
        dynamics' Jacobians ``a``, ``b`` (`linearise_dynamics`).

        Shapes:
            states (T+1, n), controls (T, m) float64 → lx (T+1, n), lxx (T+1, n, n),
            a (T, n, n), b (T, n, m).
        """
        dtype = task.noise_cov.dtype
        a, b = linearise_dynamics(task.dynamics, states[:-1], controls.to(dtype))
        grad, hess = quadratise_reward(task, states, lead=self.reward_lead)
        return {"lx": -grad, "lxx": -hess, "a": a, "b": b}

    def backward_pass(
        self,
        *,
        lx: torch.Tensor,
        lxx: torch.Tensor,
        a: torch.Tensor,
        b: torch.Tensor,
        r: torch.Tensor,
        controls: torch.Tensor,
        mu: float,
        limit: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
        """Riccati recursion on the cost's expansion; None if a Q_uu is not positive definite.

        Args:
            lx, lxx: cost gradient (T+1, n) and Hessian (T+1, n, n) of the state cost −r_t.
            a, b: (T, n, n), (T, n, m). r: (m, m). controls: ū (T, m).
            mu: regularisation added to Q_uu's diagonal.
            limit: (m,) or None; a step that would leave the box is clamped and the clamped
                dimensions get zero feedback.

        Returns:
            k (T, m), K (T, m, n), expected decrease for α = 1 (the linear term).
        """
        horizon, m = controls.shape
        eye = torch.eye(m, dtype=torch.float64, device=controls.device)
        vx, vxx = lx[-1].clone(), lxx[-1].clone()
        ks = torch.zeros_like(controls)
        gains = torch.zeros(horizon, m, a.shape[-1], dtype=torch.float64, device=controls.device)
        expected = 0.0
        for t in range(horizon - 1, -1, -1):
            at, bt, ut = a[t], b[t], controls[t]
            qx = lx[t] + at.T @ vx
            qu = r @ ut + bt.T @ vx
            vb = vxx @ bt
            qxx = lxx[t] + at.T @ vxx @ at
            quu = r + bt.T @ vb
            qux = vb.T @ at
            quu_reg = quu + mu * eye
            chol, info = torch.linalg.cholesky_ex(quu_reg)
            if int(info) != 0:
                return None
            k = -torch.cholesky_solve(qu[:, None], chol)[:, 0]
            gain = -torch.cholesky_solve(qux, chol)
            if limit is not None:
                target = ut + k
                clamped = (target > limit) | (target < -limit)
                if bool(clamped.any()):
                    kc = torch.where(clamped, torch.clamp(target, -limit, limit) - ut, 0.0)
                    free = (~clamped).to(torch.float64)
                    pf = torch.diag(free)
                    h = pf @ quu_reg @ pf + torch.diag(1.0 - free)
                    g = free * (qu + quu_reg @ kc) - kc
                    chol_h = torch.linalg.cholesky(h)
                    k = -torch.cholesky_solve(g[:, None], chol_h)[:, 0]
                    gain = -torch.cholesky_solve(pf @ qux, chol_h)
            ks[t], gains[t] = k, gain
            expected += float(k @ qu)
            vx = qx + gain.T @ quu @ k + gain.T @ qu + qux.T @ k
            vxx = qxx + gain.T @ quu @ gain + gain.T @ qux + qux.T @ gain
            vxx = 0.5 * (vxx + vxx.T)
        return ks, gains, expected

    # -- the solver -----------------------------------------------------------------------
    def solve(
        self,
        task: Task,
        *,
        initial_state: torch.Tensor | None = None,
        initial_controls: torch.Tensor | None = None,
        initial_states: torch.Tensor | None = None,
    ) -> ILQRSolution:
        """iLQR from x̄_0 (default: `mean_initial_state`) and ū (default: zeros).

        With ``initial_states`` (a nominal x̄_0 … x̄_T for ``initial_controls``, e.g. from
        another model or a trajectory that starts elsewhere), the first backward pass is taken
        around that trajectory as given, and the first forward pass from x̄_0 follows it with
        that pass's feedback (u = ū + α k + K (x − x̄)), instead of replaying ū open loop: a
        nominal through an unstable region stays usable. The first step is accepted whatever
        its cost (the given trajectory need not start at x̄_0).

        Shapes:
            initial_state (n,), initial_controls (T, m), initial_states (T+1, n).

        Raises:
            ValueError: wrong shapes or non-finite values. NotDifferentiableError: the
                task's dynamics or reward has no autograd derivatives.
        """
        task = uncompiled(task)
        n, m, horizon = task.state_dim, task.action_dim, task.horizon
        kw = {"dtype": task.noise_cov.dtype, "device": task.noise_cov.device}
        x0 = self.mean_initial_state(task) if initial_state is None else initial_state
        if not isinstance(x0, torch.Tensor) or x0.shape != (n,):
            raise ValueError(
                f"initial_state must be a tensor of shape (n={n},), got "
                f"{tuple(x0.shape) if isinstance(x0, torch.Tensor) else type(x0).__name__}"
            )
        if initial_controls is None:
            controls = torch.zeros(horizon, m, dtype=torch.float64, device=kw["device"])
        else:
            if not isinstance(initial_controls, torch.Tensor) or initial_controls.shape != (
                horizon,
                m,
            ):
                got = getattr(initial_controls, "shape", type(initial_controls).__name__)
                raise ValueError(
                    f"initial_controls must be a tensor of shape (T={horizon}, m={m}), got "
                    f"{tuple(got) if isinstance(got, torch.Size) else got}"
                )
            controls = initial_controls.to(torch.float64)
        if not (torch.isfinite(x0).all() and torch.isfinite(controls).all()):
            raise ValueError("initial_state and initial_controls must be finite")
        if initial_states is not None:
            if initial_controls is None:
                raise ValueError("initial_states needs the initial_controls that go with it")
            if not isinstance(initial_states, torch.Tensor) or initial_states.shape != (
                horizon + 1,
                n,
            ):
                got = getattr(initial_states, "shape", type(initial_states).__name__)
                raise ValueError(
                    f"initial_states must be a tensor of shape (T+1={horizon + 1}, n={n}), got "
                    f"{tuple(got) if isinstance(got, torch.Size) else got}"
                )
            if not torch.isfinite(initial_states).all():
                raise ValueError("initial_states must be finite")
        x0 = x0.to(**kw)
        limit = _limits(task)
        if limit is not None:
            controls = torch.maximum(torch.minimum(controls, limit), -limit)
        r = control_cost_matrix(task)
        scale = float(r.diagonal().mean())
        alphas = 0.5 ** torch.arange(self.line_search, dtype=torch.float64, device=x0.device)
        with torch.no_grad():
            if initial_states is None:
                states, controls = self.simulate(task, x0, controls)
                states, controls = states[0], controls[0]
            else:
                states = initial_states.to(**kw)
            cost = float(self.cost(task, states[None], controls[None], r, lead=self.reward_lead)[0])
        if not math.isfinite(cost):
            raise ValueError(f"the initial controls give a non-finite cost {cost}")
        costs, mu, converged, passes = [cost], 0.0, False, 0
        if initial_states is not None:
            cost = math.inf  # accept the first forward pass from x̄_0, whatever its cost
        gains = torch.zeros(horizon, m, n, dtype=torch.float64, device=kw["device"])
        for _ in range(self.iterations):
            passes += 1
            expansion = self.expansion(task, states, controls)
            accepted = False
            while mu <= self.max_regularisation:
                step = self.backward_pass(
                    **expansion, r=r, controls=controls, mu=mu * scale, limit=limit
                )
                if step is None:
                    mu = max(10.0 * mu, self.regularisation)
                    continue
                k, gains, _ = step
                nominal = (states.to(torch.float64), controls, k, gains)
                with torch.no_grad():
                    trial_states, trial_controls = self.simulate(
                        task, x0, controls, nominal=nominal, alphas=alphas, limit=limit
                    )
                    trial = self.cost(task, trial_states, trial_controls, r, lead=self.reward_lead)
                trial = torch.where(torch.isfinite(trial), trial, math.inf)
                best = int(trial.argmin())
                if float(trial[best]) < cost:
                    accepted = True
                    break
                mu = max(10.0 * mu, self.regularisation)
            if not accepted:
                break
            new_cost = float(trial[best])
            decrease = (cost - new_cost) / max(abs(cost), 1e-12) if math.isfinite(cost) else 1.0
            states, controls, cost = trial_states[best], trial_controls[best], new_cost
            costs.append(cost)
            if best == 0:  # a full step: relax the regularisation, to none at all
                mu = mu / 10.0 if mu > self.regularisation else 0.0
            if decrease < self.tolerance:
                converged = True
                break
        # the feedback law at the final trajectory
        expansion = self.expansion(task, states, controls)
        # unregularised where Q_uu is positive definite (the exact LQR gains of the expansion)
        mu_final, step = 0.0, None
        while step is None and mu_final <= self.max_regularisation:
            step = self.backward_pass(
                **expansion, r=r, controls=controls, mu=mu_final * scale, limit=limit
            )
            mu_final = max(10.0 * mu_final, self.regularisation)
        if step is not None:
            gains = step[1]
        xb = states[:-1].to(torch.float64)
        offset = controls - torch.einsum("tmn,tn->tm", gains, xb)
        return ILQRSolution(
            states=states.to(torch.float64),
            controls=controls,
            offset=offset,
            gain=gains,
            costs=costs,
            iterations=passes,
            converged=converged,
        )


_CACHE: dict[str, ILQRSolution] = {}


def load_trajectory(
    path: str | os.PathLike, *, key: str = "initial_trajectory"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The nominal ``states`` (T+1, n) and ``controls`` (T, m) of a file written by
    ``torch.save({"states": …, "controls": …}, path)`` (read with ``weights_only=True``).

    Args:
        key: the setting that named the file, for the error messages.

    Raises:
        FileNotFoundError: no such file. ValueError: the file lacks either tensor.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"{key}: {os.fspath(path)!r} does not exist (a nominal trajectory file, "
            "torch.save({'states': ..., 'controls': ...}); for the acrobot, "
            "python tools/acrobot_nominal.py --out <file> writes one)"
        )
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or not all(
        isinstance(data.get(k), torch.Tensor) for k in ("states", "controls")
    ):
        raise ValueError(
            f"{key}: {os.fspath(path)!r} must hold a dict with tensors 'states' "
            "(T+1, n) and 'controls' (T, m)"
        )
    return data["states"].to(torch.float64), data["controls"].to(torch.float64)


def _checked_model(
    task: Task, model: Task | None, *, horizon: int, state_dim: int, action_dim: int
) -> Task:
    """``model`` (or ``task`` when None), after checking that the policy's dimensions and the
    model's are the task's.

    Raises:
        ValueError: naming the dimension that does not fit.
    """
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    given = {"horizon": horizon, "state_dim": state_dim, "action_dim": action_dim}
    for key, value in dims.items():
        if given[key] != value:
            raise ValueError(f"{key}={given[key]} does not fit the task, whose {key} is {value}")
    solved = task if model is None else model
    for key, value in dims.items():
        if getattr(solved, key) != value:
            raise ValueError(
                f"model.{key}={getattr(solved, key)} does not fit the task, whose {key} is {value}"
            )
    return solved


def ilqr_policy(
    *,
    task: Task,
    solver: ILQR | None = None,
    model: Task | None = None,
    initial_trajectory: str | None = None,
    horizon: int,
    state_dim: int,
    action_dim: int,
    init_std: float = 1.0,
    min_std: float = 1e-3,
    ridge: float = 1e-8,
    feedback: bool = True,
    dtype: torch.dtype | str = torch.float64,
    device: str | torch.device = "cpu",
) -> LinearGaussianPolicy:
    """A `LinearGaussianPolicy` whose k_t, K_t are the iLQR law of ``task`` (Σ_t = init_std² I).

    The solution is kept per (task description, solver settings) in this process, so a
    config that is validated and then built solves once.

    Args:
        task: the task the policy is for (its dims must match the policy's); iLQR uses its
            model and reward unless ``model`` is given.
        solver: the `ILQR` settings (None: the defaults).
        model: a differentiable stand-in of ``task`` that iLQR solves on instead (the same
            horizon and dimensions), e.g. `pireps_torch.tasks.TorchNativeRobotTask` for a
            MuJoCo task; None: ``task`` itself.
        initial_trajectory: a file with a nominal trajectory (`load_trajectory`) to start
            iLQR from (`ILQR.solve`'s ``initial_states`` and ``initial_controls``); None:
            zero controls.
        horizon, state_dim, action_dim, init_std, min_std, ridge, feedback, dtype, device:
            `LinearGaussianPolicy`'s; with ``feedback=False`` only the nominal controls ū_t
            are used (K_t ≡ 0).
    """
    solver = ILQR() if solver is None else solver
    solved = _checked_model(
        task, model, horizon=horizon, state_dim=state_dim, action_dim=action_dim
    )
    policy = LinearGaussianPolicy(
        horizon=horizon,
        state_dim=state_dim,
        action_dim=action_dim,
        init_std=init_std,
        min_std=min_std,
        ridge=ridge,
        feedback=feedback,
        dtype=dtype,
        device=device,
    )
    key = repr((describe(solved), describe(solver), initial_trajectory))
    if key not in _CACHE:
        if initial_trajectory is None:
            _CACHE[key] = solver.solve(solved)
        else:
            states, controls = load_trajectory(initial_trajectory)
            _CACHE[key] = solver.solve(solved, initial_controls=controls, initial_states=states)
    solution = _CACHE[key]
    _initialise_law(policy, solution.offset, solution.gain, solution.controls)
    return policy


def _initialise_law(
    policy: LinearGaussianPolicy, offset: torch.Tensor, gain: torch.Tensor, controls: torch.Tensor
) -> None:
    """Set ``policy``'s mean to the first T steps of the law u_t = k_t + K_t x, or, for a
    policy with ``feedback=False``, to the law's nominal controls ū_t (K_t ≡ 0)."""
    horizon = policy.offset.shape[0]
    if policy.feedback:
        policy.initialise(offset=offset[:horizon], gain=gain[:horizon])
    else:
        policy.initialise(offset=controls[:horizon], gain=torch.zeros_like(gain[:horizon]))


def tracking_law(
    task: Task,
    states: torch.Tensor,
    controls: torch.Tensor,
    *,
    state_weight: Sequence[float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """The time-varying LQR that tracks a nominal trajectory of ``task``'s model.

    With A_t, B_t of the model along (x̄_t, ū_t) (`linearise_dynamics`), the state cost
    Q = diag(``state_weight``) on every state and the control cost R = λ Σ_ε⁻¹ of a
    deterministic policy (docs/algorithm.md §1), the Riccati recursion of Σ_t δxᵀQδx + δuᵀRδu
    gives u_t = ū_t + K_t (x − x̄_t), returned as offset k_t = ū_t − K_t x̄_t and gain K_t.
    The box is left to the system's saturation (a nominal inside the limits keeps room for
    the feedback). Unlike the iLQR law, whose gains come from the task's own cost and vanish
    where a nominal control sits at its limit, these hold the whole nominal.

    Shapes:
        states (T+1, n), controls (T, m) → offset (T, m), gain (T, m, n), float64.

    Raises:
        ValueError: wrong shapes, a weight that is negative or not finite, or non-finite
            trajectories. NotDifferentiableError: the model has no autograd derivatives.
    """
    n, m = task.state_dim, task.action_dim
    if states.ndim != 2 or states.shape[-1] != n or controls.shape != (states.shape[0] - 1, m):
        raise ValueError(
            f"states (T+1, n={n}) and controls (T, m={m}) expected, got {tuple(states.shape)} "
            f"and {tuple(controls.shape)}"
        )
    weight = torch.as_tensor(list(state_weight), dtype=torch.float64)
    if weight.shape != (n,) or not bool(torch.isfinite(weight).all() and (weight >= 0).all()):
        raise ValueError(f"state_weight must be {n} finite numbers >= 0, got {list(state_weight)}")
    if not bool(torch.isfinite(states).all() and torch.isfinite(controls).all()):
        raise ValueError("the nominal states and controls must be finite")
    states, controls = states.to(torch.float64), controls.to(torch.float64)
    dtype = task.noise_cov.dtype
    a, b = linearise_dynamics(task.dynamics, states[:-1].to(dtype), controls.to(dtype))
    lxx = torch.diag(weight).expand(states.shape[0], n, n).clone()
    step = ILQR().backward_pass(
        lx=torch.zeros_like(states),
        lxx=lxx,
        a=a,
        b=b,
        r=control_cost_matrix(task),
        controls=controls,
        mu=0.0,
        limit=None,
    )
    if step is None:  # Q ⪰ 0 and R ≻ 0: Q_uu is positive definite
        raise ValueError("the tracking Riccati recursion failed: R must be positive definite")
    gain = step[1]
    return controls - torch.einsum("tmn,tn->tm", gain, states[:-1]), gain


def tracking_policy(
    *,
    task: Task,
    trajectory: str,
    state_weight: Sequence[float],
    model: Task | None = None,
    horizon: int,
    state_dim: int,
    action_dim: int,
    init_std: float = 1.0,
    min_std: float = 1e-3,
    ridge: float = 1e-8,
    feedback: bool = True,
    dtype: torch.dtype | str = torch.float64,
    device: str | torch.device = "cpu",
) -> LinearGaussianPolicy:
    """A `LinearGaussianPolicy` whose k_t, K_t are the `tracking_law` of a nominal trajectory
    (Σ_t = init_std² I); a config names it as ``policy._target_`` (conf/experiment/
    acrobot_tracking.yaml).

    Args:
        task: the task the policy is for (its dims must match the policy's).
        trajectory: a file with the nominal (`load_trajectory`), at least T steps long; the
            law of its first T steps is used (a longer nominal, e.g. resting at the goal
            after T, gives the last steps the gains of a longer horizon).
        state_weight: Q's diagonal, one weight per state dimension.
        model: a differentiable stand-in of ``task`` whose linearisation is used (e.g.
            `pireps_torch.tasks.TorchNativeRobotTask`); None: ``task`` itself.
        horizon, state_dim, action_dim, init_std, min_std, ridge, feedback, dtype, device:
            `LinearGaussianPolicy`'s; with ``feedback=False`` only the nominal controls.
    """
    linearised = _checked_model(
        task, model, horizon=horizon, state_dim=state_dim, action_dim=action_dim
    )
    states, controls = load_trajectory(trajectory, key="trajectory")
    if controls.shape[0] < horizon or states.shape[0] != controls.shape[0] + 1:
        raise ValueError(
            f"trajectory {trajectory!r}: {controls.shape[0]} controls and {states.shape[0]} "
            f"states, expected at least T = {horizon} controls and one state more"
        )
    offset, gain = tracking_law(linearised, states, controls, state_weight=state_weight)
    policy = LinearGaussianPolicy(
        horizon=horizon,
        state_dim=state_dim,
        action_dim=action_dim,
        init_std=init_std,
        min_std=min_std,
        ridge=ridge,
        feedback=feedback,
        dtype=dtype,
        device=device,
    )
    _initialise_law(policy, offset, gain, controls)
    return policy
