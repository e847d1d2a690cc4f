"""The planar n-link pendulum of the paper's swing-up tasks (docs/algorithm.md §1, §5).

Conventions (docs/algorithm.md §1): joint angles q_i are relative to the previous link, q = 0 is all
links upright, the absolute angle of link i is θ_i = q_1 + … + q_i and the link points along
(sin θ_i, cos θ_i) in the (x, z) plane, z up, gravity along −z. State x = [q, q̇] (size 2n),
action = joint torques (size n); torque i acts between link i−1 and link i (joint 1 on the base).

Derivation. With c_i the distance from joint i to the centre of mass of link i and
μ_i = Σ_{k>i} m_k the mass outboard of link i, the first moments are b_i = m_i c_i + l_i μ_i and
the coupling coefficients a_ii = I_i + m_i c_i² + l_i² μ_i, a_ij = a_ji = l_i b_j (i < j).
In absolute angles, from the centre-of-mass velocities,

    KE = ½ Σ_ij a_ij cos(θ_i − θ_j) θ̇_i θ̇_j,          PE = g Σ_i b_i cos θ_i,
    M_abs = a ∘ cos(θ_i − θ_j),
    h_abs,i = Σ_j a_ij sin(θ_i − θ_j) θ̇_j² − g b_i sin θ_i   (Coriolis/centrifugal + gravity).

With θ = L q (L the lower-triangular matrix of ones) the joint torques do work τᵀq̇, so the
generalised force in absolute angles is L⁻ᵀτ, and in joint coordinates
M = Lᵀ M_abs L, bias = Lᵀ h_abs + f ∘ q̇, M q̈ = τ − bias. The forward dynamics solve in
absolute angles, M_abs θ̈ = L⁻ᵀ(τ − f ∘ q̇) − h_abs, and return q̈ = L⁻¹θ̈, so M itself is never
formed on the hot path (L⁻¹ is the identity minus the subdiagonal: differences of neighbours).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from pireps_torch.describe import SelfDescribing
from pireps_torch.dynamics.fused import (
    ChainCoefficients,
    CompiledAdvance,
    TwoLinkRowConstants,
    advance,
    two_link_accel,
    two_link_semi_implicit_rows,
)
from pireps_torch.validation import check_positive_int, resolve_dtype

INTEGRATORS = ("semi_implicit_euler", "rk4", "euler")
# Eagerly, chains of n >= 3 links use the batched LU solve below this batch size and the
# unrolled column form (fused.py) from it on.
_COLUMNS_MIN_BATCH = 4096


def _per_link(
    name: str,
    value: float | Sequence[float] | torch.Tensor,
    num_links: int,
    *,
    minimum: float,
    strict: bool,
    maximum: float | None = None,
) -> torch.Tensor:
    """One float64 value per link from a scalar or a sequence, checked against the bounds.

    Returns:
        shape (num_links,), float64 on the CPU.
    """
    try:
        values = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(
            f"{name} must be a number or a sequence of numbers, got {value!r}"
        ) from error
    if values.dim() == 0:
        values = values.expand(num_links).clone()
    if values.dim() != 1 or values.numel() != num_links:
        raise ValueError(
            f"{name} must be a number or have num_links = {num_links} entries, "
            f"got shape {tuple(values.shape)}"
        )
    below = values <= minimum if strict else values < minimum
    above = values > maximum if maximum is not None else torch.zeros_like(below)
    if not torch.isfinite(values).all() or below.any() or above.any():
        bound = f"{'>' if strict else '>='} {minimum}"
        if maximum is not None:
            bound += f" and <= {maximum}"
        raise ValueError(f"{name} must be finite and {bound}, got {values.tolist()}")
    return values


class NLinkPendulum(SelfDescribing):
    """A planar chain of n rigid links on a fixed base, actuated at every joint.

    Every method is batched over leading dimensions and computes in the constructor's dtype
    and device (inputs are converted to them).

    Args:
        num_links: n >= 1.
        dt: seconds per control step; the control is held constant over it.
        link_lengths: l_i in m, one value for all links or one per link.
        link_masses: m_i in kg.
        com_fractions: distance of the centre of mass from the link's joint, as a fraction of
            l_i, in [0, 1].
        inertias: I_i about the centre of mass in kg·m²; None gives uniform rods, m_i l_i²/12.
        friction: viscous friction per joint in N·m·s.
        torque_limit: symmetric clip of the total control ũ in N·m (docs/algorithm.md §1, the
            saturation is part of the dynamics); None means no clip.
        integrator: "semi_implicit_euler" (qd += h q̈(q, qd); q += h qd), "rk4" or "euler"
            (explicit).
        substeps: integration substeps of dt / substeps per control step.
        gravity: g in m/s², acting along −z.
        dtype: floating dtype of every computation (a torch.dtype or "float64"/"float32").
        device: device of every computation.
        compile: run each control step's substep loop through ``torch.compile`` (fused into
            one kernel; pays for batches of thousands and long runs, see docs/performance.md).
            The first step compiles for tens of seconds (2 cores: 47 s of CPU with an empty
            inductor cache, 17 s with a warm one), more than the ~0.1 s it saves per N = 800
            rollout returns in the default 100-iteration run, so it is off by default (measure
            with ``tools/bench.py --sections train --cold-compile``); if compiling fails the
            step logs a warning and runs eagerly. Batches of one state and steps that need gradients
            always run eagerly.
    """

    def __init__(
        self,
        *,
        num_links: int,
        dt: float,
        link_lengths: float | Sequence[float] = 1.0,
        link_masses: float | Sequence[float] = 1.0,
        com_fractions: float | Sequence[float] = 0.5,
        inertias: float | Sequence[float] | None = None,
        friction: float | Sequence[float] = 0.0,
        torque_limit: float | Sequence[float] | None = None,
        integrator: str = "semi_implicit_euler",
        substeps: int = 10,
        gravity: float = 9.81,
        dtype: torch.dtype | str = torch.float64,
        device: str | torch.device = "cpu",
        compile: bool = False,
    ) -> None:
        check_positive_int("num_links", num_links)
        dtype = resolve_dtype(dtype) if isinstance(dtype, str) else dtype
        n = num_links
        if (
            isinstance(dt, bool)
            or not isinstance(dt, (int, float))
            or not dt > 0
            or not math.isfinite(dt)
        ):
            raise ValueError(f"dt must be > 0 and finite, got {dt!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        check_positive_int("substeps", substeps)
        if (
            isinstance(gravity, bool)
            or not isinstance(gravity, (int, float))
            or not math.isfinite(gravity)
        ):
            raise ValueError(f"gravity must be a finite number, got {gravity!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        lengths = _per_link("link_lengths", link_lengths, n, minimum=0.0, strict=True)
        masses = _per_link("link_masses", link_masses, n, minimum=0.0, strict=True)
        fractions = _per_link(
            "com_fractions", com_fractions, n, minimum=0.0, strict=False, maximum=1.0
        )
        rod = masses * lengths**2 / 12.0
        inertia = (
            rod
            if inertias is None
            else _per_link("inertias", inertias, n, minimum=0.0, strict=False)
        )
        viscous = _per_link("friction", friction, n, minimum=0.0, strict=False)
        limit = None
        if torque_limit is not None:
            limit = _per_link("torque_limit", torque_limit, n, minimum=0.0, strict=True)

        self.num_links = n
        self.state_dim = 2 * n
        self.action_dim = n
        self.dt = float(dt)
        self.substeps = substeps
        self.integrator = integrator
        self.gravity = float(gravity)
        self.dtype = dtype
        self.device = torch.device(device)
        self.compile = bool(compile)

        def put(t: torch.Tensor) -> torch.Tensor:
            return t.to(dtype=dtype, device=self.device)

        self.link_lengths = put(lengths)
        self.link_masses = put(masses)
        self.com_fractions = put(fractions)
        self.inertias = put(inertia)
        self.friction = put(viscous)
        self.torque_limit = None if limit is None else put(limit)
        self._neg_torque_limit = None if limit is None else put(-limit)

        # Coefficients of the module docstring, built in float64 and cast once.
        com = fractions * lengths  # c_i
        outboard = masses.flip(0).cumsum(0).flip(0) - masses  # μ_i = Σ_{k>i} m_k
        moment = masses * com + lengths * outboard  # b_i
        coupling = torch.triu(lengths[:, None] * moment[None, :], diagonal=1)
        coupling = (
            coupling + coupling.T + torch.diag(inertia + masses * com**2 + lengths**2 * outboard)
        )
        ones = torch.ones(n, n, dtype=torch.float64)
        self._coupling = put(coupling)  # a, (n, n)
        self._gravity_moment = put(self.gravity * moment)  # g b, (n,)
        self._lower = put(torch.tril(ones))  # L: θ = L q
        self._lower_inv = put(
            torch.eye(n, dtype=torch.float64) - torch.tril(ones, -1).triu(-1)
        )  # L⁻¹
        # The fused substep loop (fused.py) reads the constants as Python floats.
        self._coefficients = ChainCoefficients(
            tuple(tuple(row) for row in coupling.tolist()),
            tuple((self.gravity * moment).tolist()),
            tuple(viscous.tolist()),
        )
        self._row_constants = (
            TwoLinkRowConstants.build(self._coefficients, dtype, self.device) if n == 2 else None
        )

    # ----------------------------------------------------------------------------- kinematics

    def _as(self, value: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(value, dtype=self.dtype, device=self.device)

    def joint_positions(self, q: torch.Tensor) -> torch.Tensor:
        """Base and link-end positions in the (x, z) plane.

        Args:
            q: joint angles, shape (..., n).

        Returns:
            shape (..., n + 1, 2): the base (0, 0), then the end of each link, as (x, z).
        """
        theta = self._as(q).cumsum(-1)  # (..., n)
        segments = self.link_lengths[:, None] * torch.stack(
            (theta.sin(), theta.cos()), -1
        )  # (..., n, 2)
        ends = segments.cumsum(-2)
        return torch.cat((torch.zeros_like(ends[..., :1, :]), ends), -2)

    def _absolute_terms(
        self, q: torch.Tensor, qd: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """M_abs (..., n, n) and, given qd, h_abs (..., n), in absolute angles (module docstring)."""
        theta = q.cumsum(-1)  # (..., n)
        diff = theta[..., :, None] - theta[..., None, :]  # θ_i − θ_j, (..., n, n)
        mass_abs = self._coupling * diff.cos()
        if qd is None:
            return mass_abs, None
        theta_dot_sq = qd.cumsum(-1).square()  # θ̇², (..., n)
        centrifugal = ((self._coupling * diff.sin()) @ theta_dot_sq[..., None]).squeeze(-1)
        return mass_abs, centrifugal - self._gravity_moment * theta.sin()

    # ----------------------------------------------------------------------------- dynamics

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """Joint-space mass matrix M(q) = Lᵀ M_abs L.

        Args:
            q: joint angles, shape (..., n).

        Returns:
            shape (..., n, n), symmetric positive definite.
        """
        mass_abs, _ = self._absolute_terms(self._as(q))
        return self._lower.T @ mass_abs @ self._lower

    def bias(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Coriolis/centrifugal + gravity + viscous friction torques, so that M q̈ = τ − bias.

        Args:
            q: joint angles, shape (..., n).
            qd: joint velocities, shape (..., n).

        Returns:
            shape (..., n).
        """
        qd = self._as(qd)
        _, h_abs = self._absolute_terms(self._as(q), qd)
        return h_abs @ self._lower + self.friction * qd  # rows: Lᵀ h_abs + f q̇

    def forward_dynamics(
        self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor
    ) -> torch.Tensor:
        """Joint accelerations q̈ = M(q)⁻¹(τ − bias(q, q̇)), unsaturated τ.

        Args:
            q: joint angles, shape (..., n).
            qd: joint velocities, shape (..., n).
            tau: joint torques, shape (..., n).

        Returns:
            q̈, shape (..., n).
        """
        return self._qdd(self._as(q), self._as(qd), self._as(tau))

    def _qdd(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        if self.num_links == 2:
            return torch.stack(
                two_link_accel(q.unbind(-1), qd.unbind(-1), tau.unbind(-1), self._coefficients),
                -1,
            )
        mass_abs, h_abs = self._absolute_terms(q, qd)
        rhs = (tau - self.friction * qd) @ self._lower_inv - h_abs  # rows: L⁻ᵀ(τ − f q̇) − h_abs
        # A batched LU solve: on the CPU at batch 800, n = 3…6, it takes half the time of
        # cholesky_ex + cholesky_solve, and partial pivoting is stable for M_abs (positive
        # definite). The _ex form skips the error check that would synchronise a GPU.
        theta_dd, _ = torch.linalg.solve_ex(mass_abs, rhs)
        return theta_dd @ self._lower_inv.T  # rows: q̈ = L⁻¹ θ̈

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """Total mechanical energy, kinetic plus potential (zero potential at the base height).

        Args:
            x: states [q, q̇], shape (..., 2n).

        Returns:
            shape (...).
        """
        x = self._as(x)
        q, qd = x[..., : self.num_links], x[..., self.num_links :]
        mass_abs, _ = self._absolute_terms(q)
        theta_dot = qd.cumsum(-1)
        kinetic = 0.5 * (theta_dot[..., None, :] @ mass_abs @ theta_dot[..., :, None])[..., 0, 0]
        return kinetic + (self._gravity_moment * q.cumsum(-1).cos()).sum(-1)

    # ----------------------------------------------------------------------------- stepping

    @property
    def angle_dims(self) -> int:
        """The leading state entries that are angles: the n joint angles q."""
        return self.num_links

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """sat(ũ) = clip(ũ, −torque_limit, torque_limit), the identity without a limit.

        Args:
            u: total controls, shape (..., n).

        Returns:
            shape (..., n).
        """
        u = self._as(u)
        if self.torque_limit is None:
            return u
        return torch.clamp(u, self._neg_torque_limit, self.torque_limit)

    def step(
        self,
        t: int,
        x: torch.Tensor,
        u: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Advance one control step of dt with sat(ũ) held constant (docs/algorithm.md §1).

        Args:
            t: control step index (unused: the system is time-invariant).
            x: states [q, q̇], shape (..., 2n).
            u: total controls ũ, shape (..., n); leading dimensions broadcast against x's.
            generator: unused: the system is deterministic.

        Returns:
            x_{t+1}, shape (..., 2n) with the broadcast leading dimensions.
        """
        n = self.num_links
        x, tau = self._as(x), self.saturate(u)
        if x.shape[-1] != 2 * n or tau.shape[-1] != n:
            raise ValueError(
                f"step expects x (..., {2 * n}) and u (..., {n}), "
                f"got {tuple(x.shape)} and {tuple(tau.shape)}"
            )
        if x.ndim == 2 and tau.shape == (x.shape[0], n):  # a batch (B, 2n): as it is
            return self._advance(x, tau)
        batch = torch.broadcast_shapes(x.shape[:-1], tau.shape[:-1])
        flat_x = x.expand(*batch, 2 * n).reshape(-1, 2 * n)
        flat_tau = tau.expand(*batch, n).reshape(-1, n)
        return self._advance(flat_x, flat_tau).reshape(*batch, 2 * n)

    def _advance(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """The substep loop of one control step, x (B, 2n), saturated τ (B, n) → (B, 2n)."""
        n, h = self.num_links, self.dt / self.substeps
        options = {"integrator": self.integrator, "substeps": self.substeps, "h": h}
        needs_grad = torch.is_grad_enabled() and (x.requires_grad or tau.requires_grad)
        if self.compile and x.shape[0] > 1 and not needs_grad:
            with torch.no_grad():
                fused = CompiledAdvance.call(x, tau, self._coefficients, **options)
            if fused is not None:
                return fused
        # The double link's default integrator runs on in-place rows (fused.py, 22 ops per
        # substep, bit-identical to the column form); those ops carry no autograd.
        rows = self._row_constants is not None and self.integrator == "semi_implicit_euler"
        if rows and not needs_grad:
            return two_link_semi_implicit_rows(
                x, tau, self._row_constants, substeps=self.substeps, h=h
            )
        # The column form (fused.py) is one elementwise op per term: for the double link it
        # is always the cheaper program; for n links it beats the batched LU solve once the
        # ops are long enough to hide their dispatch (measured crossover ~2-4k states).
        if n <= 2 or x.shape[0] >= _COLUMNS_MIN_BATCH:
            return advance(x, tau, self._coefficients, **options)
        q, qd = x[..., :n], x[..., n:]
        f = self._qdd
        for _ in range(self.substeps):
            if self.integrator == "semi_implicit_euler":
                qd = qd + h * f(q, qd, tau)
                q = q + h * qd
            elif self.integrator == "euler":
                q, qd = q + h * qd, qd + h * f(q, qd, tau)
            else:  # rk4 on (q, q̇)
                k1 = f(q, qd, tau)
                qd2 = qd + 0.5 * h * k1
                k2 = f(q + 0.5 * h * qd, qd2, tau)
                qd3 = qd + 0.5 * h * k2
                k3 = f(q + 0.5 * h * qd2, qd3, tau)
                qd4 = qd + h * k3
                k4 = f(q + h * qd3, qd4, tau)
                q = q + (h / 6.0) * (qd + 2.0 * qd2 + 2.0 * qd3 + qd4)
                qd = qd + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return torch.cat((q, qd), -1)
