"""The n-link pendulum's substep loop on per-joint columns, for fusion by ``torch.compile``.

`NLinkPendulum` (nlink.py) derives the equations; this module evaluates the same forward
dynamics with every quantity a (B,) column — q_i, q̇_i, M_abs[i][j], … — so that one control
step's whole substep loop is a single chain of elementwise operations. ``torch.compile`` turns
that into one loop over the batch (one C++/OpenMP or Triton kernel), where the eager tensor
program pays a dispatch per operation per substep. The 2×2 system of the double link is
solved in closed form; for n links, M_abs θ̈ = rhs is solved by a Cholesky factorisation
unrolled over the n(n+1)/2 entries (M_abs is symmetric positive definite).

The functions are plain torch code and run eagerly as well: the double-link eager path of
`NLinkPendulum` is `advance` itself, and the tests compare the n-link columns with the batched
LU solve of nlink.py.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import ClassVar, NamedTuple

import torch

log = logging.getLogger(__name__)

Columns = list[torch.Tensor]


class ChainCoefficients(NamedTuple):
    """The constants of the equations of motion as Python floats (nlink.py's docstring).

    Attributes:
        coupling: a_ij, n rows of n.
        gravity_moment: g b_i, n values.
        friction: f_i, n values.
    """

    coupling: tuple[tuple[float, ...], ...]
    gravity_moment: tuple[float, ...]
    friction: tuple[float, ...]


def two_link_accel(
    q: Sequence[torch.Tensor],
    qd: Sequence[torch.Tensor],
    tau: Sequence[torch.Tensor],
    c: ChainCoefficients,
) -> Columns:
    """q̈ of the double link with the 2×2 system in absolute angles solved in closed form.

    Args:
        q, qd, tau: two columns each, shape (B,).

    Returns:
        [q̈_1, q̈_2], shape (B,) each.
    """
    (a11, a12), (_, a22) = c.coupling
    gb1, gb2 = c.gravity_moment
    f1, f2 = c.friction
    q1, q2 = q
    v1, v2 = qd
    # Fused multiply-adds (add with alpha, addcmul) keep the eager op count low: every op
    # here is one dispatch per substep at small batches.
    w1, w2 = torch.add(tau[0], v1, alpha=-f1), torch.add(tau[1], v2, alpha=-f2)
    s2 = q2.sin()  # θ_2 − θ_1 = q_2
    # rhs = L⁻ᵀ(τ − f q̇) − h_abs, with sin(θ_1 − θ_2) = −s2 and θ̇_2 = v1 + v2
    r1 = torch.add(torch.addcmul(w1 - w2, s2, (v1 + v2).square(), value=a12), q1.sin(), alpha=gb1)
    r2 = torch.add(torch.addcmul(w2, s2, v1.square(), value=-a12), (q1 + q2).sin(), alpha=gb2)
    off = a12 * q2.cos()
    inv_det = (a11 * a22 - off.square()).reciprocal()
    dd1 = torch.addcmul(a22 * r1, off, r2, value=-1.0) * inv_det
    dd2 = torch.addcmul(a11 * r2, off, r1, value=-1.0) * inv_det
    return [dd1, dd2 - dd1]


def chain_accel(
    q: Sequence[torch.Tensor],
    qd: Sequence[torch.Tensor],
    tau: Sequence[torch.Tensor],
    c: ChainCoefficients,
) -> Columns:
    """q̈ of the n-link chain: M_abs θ̈ = L⁻ᵀ(τ − f q̇) − h_abs by an unrolled Cholesky solve.

    Args:
        q, qd, tau: n columns each, shape (B,).

    Returns:
        q̈ as n columns, shape (B,) each.
    """
    n = len(q)
    a, gb, f = c.coupling, c.gravity_moment, c.friction
    theta, omega = [q[0]], [qd[0]]
    for i in range(1, n):
        theta.append(theta[-1] + q[i])
        omega.append(omega[-1] + qd[i])
    sin, cos = [t.sin() for t in theta], [t.cos() for t in theta]
    omega_sq = [w.square() for w in omega]
    w = [tau[i] - f[i] * qd[i] for i in range(n)]
    # cos and sin of θ_i − θ_j from those of θ: 2n transcendentals instead of n²
    cos_d = {(i, j): cos[i] * cos[j] + sin[i] * sin[j] for i in range(n) for j in range(i)}
    sin_d = {(i, j): sin[i] * cos[j] - cos[i] * sin[j] for i in range(n) for j in range(i)}
    rhs = []
    for i in range(n):
        r = (w[i] - w[i + 1] if i + 1 < n else w[i]) + gb[i] * sin[i]
        for j in range(n):
            if j != i:  # sin(θ_i − θ_j) = −sin(θ_j − θ_i)
                s_ij = sin_d[i, j] if j < i else -sin_d[j, i]
                r = r - a[i][j] * s_ij * omega_sq[j]
        rhs.append(r)
    # M_abs = L Lᵀ, lower factor by columns; inv[j] = 1 / L_jj
    low: dict[tuple[int, int], torch.Tensor] = {}
    inv: list[torch.Tensor | float] = []
    for j in range(n):
        d = a[j][j]
        for k in range(j):
            d = d - low[j, k].square()
        inv.append(torch.rsqrt(d) if isinstance(d, torch.Tensor) else d**-0.5)
        for i in range(j + 1, n):
            s = a[i][j] * cos_d[i, j]
            for k in range(j):
                s = s - low[i, k] * low[j, k]
            low[i, j] = s * inv[j]
    y: Columns = []
    for i in range(n):  # L y = rhs
        s = rhs[i]
        for k in range(i):
            s = s - low[i, k] * y[k]
        y.append(s * inv[i])
    dd: Columns = [y[0]] * n
    for i in reversed(range(n)):  # Lᵀ θ̈ = y
        s = y[i]
        for k in range(i + 1, n):
            s = s - low[k, i] * dd[k]
        dd[i] = s * inv[i]
    return [dd[0]] + [dd[i] - dd[i - 1] for i in range(1, n)]  # q̈ = L⁻¹ θ̈


def advance(
    x: torch.Tensor,
    tau: torch.Tensor,
    c: ChainCoefficients,
    *,
    integrator: str,
    substeps: int,
    h: float,
    dim: int = -1,
) -> torch.Tensor:
    """One control step: ``substeps`` integration steps of size h with the torques held.

    Args:
        x: states [q, q̇], shape (B, 2n) (or (2n, B) with ``dim=0``).
        tau: saturated torques, shape (B, n) (or (n, B) with ``dim=0``).
        c: the chain's constants.
        integrator: "semi_implicit_euler", "euler" or "rk4" (as `NLinkPendulum`).
        substeps: number of substeps.
        h: substep length, dt / substeps.
        dim: the dimension of the state's components; with 0 every column is contiguous,
            which lets the compiled loop load and store whole vectors.

    Returns:
        x_{t+1}, shape as x.
    """
    n = tau.shape[dim]
    accel = two_link_accel if n == 2 else chain_accel
    cols = x.unbind(dim)
    q, qd, u = list(cols[:n]), list(cols[n:]), tau.unbind(dim)

    def axpy(y: Columns, alpha: float, z: Columns) -> Columns:
        return [torch.add(yi, zi, alpha=alpha) for yi, zi in zip(y, z)]  # noqa: B905 (n columns each; traced by torch.compile)

    for _ in range(substeps):
        if integrator == "semi_implicit_euler":
            qd = axpy(qd, h, accel(q, qd, u, c))
            q = axpy(q, h, qd)
        elif integrator == "euler":
            q, qd = axpy(q, h, qd), axpy(qd, h, accel(q, qd, u, c))
        else:  # rk4 on (q, q̇)
            k1 = accel(q, qd, u, c)
            qd2 = axpy(qd, 0.5 * h, k1)
            k2 = accel(axpy(q, 0.5 * h, qd), qd2, u, c)
            qd3 = axpy(qd, 0.5 * h, k2)
            k3 = accel(axpy(q, 0.5 * h, qd2), qd3, u, c)
            qd4 = axpy(qd, h, k3)
            k4 = accel(axpy(q, h, qd3), qd4, u, c)
            q = [
                qi + (h / 6.0) * (a + 2.0 * b + 2.0 * cc + d)
                for qi, a, b, cc, d in zip(q, qd, qd2, qd3, qd4)  # noqa: B905 (as in axpy)
            ]
            qd = [
                vi + (h / 6.0) * (a + 2.0 * b + 2.0 * cc + d)
                for vi, a, b, cc, d in zip(qd, k1, k2, k3, k4)  # noqa: B905 (as in axpy)
            ]
    return torch.stack(q + qd, dim)


class TwoLinkRowConstants(NamedTuple):
    """The double link's constants as (k, 1) tensors of the state's dtype and device, for
    `two_link_semi_implicit_rows` (built once per system: a tensor per call costs more than
    the op it feeds)."""

    neg_friction: torch.Tensor  # (−f_1, −f_2)
    gravity_moment: torch.Tensor  # (g b_1, g b_2)
    centrifugal: torch.Tensor  # (a_12, −a_12): the terms of r_1 and r_2
    diagonal: torch.Tensor  # (a_22, a_11): the adjugate's diagonal, rows of θ̈_1, θ̈_2
    det_constant: torch.Tensor  # a_11 a_22, 0-dim
    state_rows: torch.Tensor  # (0, 1, 3, 4): where q_1, q_2, q̇_1, q̇_2 sit in the state rows
    a12: float

    @classmethod
    def build(
        cls, c: ChainCoefficients, dtype: torch.dtype, device: torch.device
    ) -> TwoLinkRowConstants:
        (a11, a12), (_, a22) = c.coupling

        def column(*values: float) -> torch.Tensor:
            return torch.tensor(values, dtype=dtype, device=device)[:, None]

        return cls(
            column(-c.friction[0], -c.friction[1]),
            column(*c.gravity_moment),
            column(a12, -a12),
            column(a22, a11),
            torch.tensor(a11 * a22, dtype=dtype, device=device),
            torch.tensor((0, 1, 3, 4), device=device),
            a12,
        )


def two_link_semi_implicit_rows(
    x: torch.Tensor, tau: torch.Tensor, k: TwoLinkRowConstants, *, substeps: int, h: float
) -> torch.Tensor:
    """`advance` of the double link with semi-implicit Euler, eagerly in fewer ops.

    The arithmetic of `two_link_accel` inside `advance`, operation for operation (the
    result is bit-identical), on the rows of a few (k, B) buffers updated in place: the
    two joints' updates, the two components of the right-hand side and of the solve are
    one op each, sin q_1, sin q_2 and sin(q_1 + q_2) are one op, constants enter as the
    ``alpha``/``value`` of fused ops or as (k, 1) tensors (a Python-float factor becomes a
    tensor of its own in every op), and no op allocates: 22 ops per substep instead of 30.

    Args:
        x: states [q, q̇], shape (B, 4).
        tau: saturated torques, shape (B, 2).
        k: the chain's constants (`TwoLinkRowConstants.build`).
        substeps, h: as `advance`.

    Returns:
        x_{t+1}, shape (B, 4) (a transposed view of a (4, B) buffer).
    """
    batch = x.shape[0]
    # One allocation for the state rows and the work rows. State rows q_1, q_2, q_1 + q_2,
    # q̇_1, q̇_2 and a row of zeros: the three angles whose sines are needed are adjacent,
    # and (q̇_2, 0) + q̇_1 gives both speeds (θ̇_2, θ̇_1) in one op.
    buffer = torch.empty(19, batch, dtype=x.dtype, device=x.device)
    z, torques, sines, rhs, work, speeds, off, det = buffer.split((6, 2, 3, 2, 2, 2, 1, 1))
    z[5].zero_()
    z[:5].index_copy_(0, k.state_rows, x.T)
    torques.copy_(tau.T)
    q, v, angles, v2_zero = z[0:2], z[3:5], z[0:3], z[4:6]
    q1, q2, q12, v1 = z[:4].unbind(0)
    off, det = off[0], det[0]
    s1_s12, s2 = sines[0::2], sines[1]  # sin q_1 and sin(q_1 + q_2), (2, B); sin q_2, (B,)
    r1, r2 = rhs.unbind(0)
    dd1, dd2 = work.unbind(0)
    for _ in range(substeps):
        torch.add(q1, q2, out=q12)
        torch.sin(angles, out=sines)
        torch.cos(q2, out=off).mul_(k.a12)  # a_12 cos(θ_1 − θ_2)
        torch.addcmul(torques, k.neg_friction, v, out=rhs)  # w = τ − f q̇
        r1.sub_(r2)  # L⁻ᵀ w = (w_1 − w_2, w_2)
        torch.add(v2_zero, v1, out=speeds)  # θ̇_2 = q̇_1 + q̇_2; θ̇_1 = q̇_1 (+ 0)
        speeds.square_()
        torch.mul(k.centrifugal, s2, out=work)  # ±a_12 sin(θ_2 − θ_1)
        rhs.addcmul_(work, speeds).addcmul_(k.gravity_moment, s1_s12)  # − h_abs
        torch.square(off, out=det)
        torch.sub(k.det_constant, det, out=det).reciprocal_()  # 1 / det M_abs
        torch.mul(k.diagonal, rhs, out=work)  # adj(M_abs) rhs …
        dd1.addcmul_(off, r2, value=-1.0)
        dd2.addcmul_(off, r1, value=-1.0)
        work.mul_(det)  # … / det = θ̈
        dd2.sub_(dd1)  # q̈ = L⁻¹ θ̈
        v.add_(work, alpha=h)
        q.add_(v, alpha=h)
    return z.index_select(0, k.state_rows).T


def _advance_small(*args, **kwargs) -> torch.Tensor:
    return advance(*args, **kwargs)


def _advance_large(*args, **kwargs) -> torch.Tensor:
    return advance(*args, **kwargs)


class CompiledAdvance:
    """`advance` under ``torch.compile``, with a clean eager fallback.

    The compiled loop takes the states with contiguous components, (2n, B), so inductor
    vectorises it. Inductor decides at compile time, from the batch size it first sees,
    whether the loop is split over threads, so batches from ``PARALLEL_MIN_BATCH`` on use a
    second compiled function (a separate code object) that is; small batches stay on one
    thread, which on a busy machine avoids OpenMP hand-offs that cost more than they save.

    The chain's constants are baked into the kernel, so each distinct chain (constants, n,
    integrator, substeps, dtype, device) compiles once per process and size class, for every
    batch size in it (dynamic shapes): tens of seconds on 2 CPU cores, less when inductor's
    disk cache already holds the kernel. Dynamo keeps up to
    ``torch._dynamo.config.recompile_limit`` (8) variants; further chains then run eagerly.
    If compiling or running the compiled code fails (no C++ compiler, an unsupported
    platform or Python), the failure is logged once and every later call returns None,
    which tells the caller to run eagerly.
    """

    PARALLEL_MIN_BATCH = 8192
    _compiled: ClassVar[dict[bool, object]] = {}
    failed = False

    @classmethod
    def call(
        cls, x: torch.Tensor, tau: torch.Tensor, c: ChainCoefficients, **kwargs
    ) -> torch.Tensor | None:
        """x_{t+1} (B, 2n) from x (B, 2n) and saturated τ (B, n), or None: run eagerly."""
        if cls.failed:
            return None
        large = x.shape[0] >= cls.PARALLEL_MIN_BATCH
        try:
            if large not in cls._compiled:
                # Large batches: a parallel loop whatever the first batch size was (this
                # also keeps the two variants apart in inductor's kernel cache).
                options = {"cpp.dynamic_threads": True} if large else None
                fn = _advance_large if large else _advance_small
                cls._compiled[large] = torch.compile(
                    fn, dynamic=True, fullgraph=True, options=options
                )
            rows = cls._compiled[large](x.T.contiguous(), tau.T.contiguous(), c, dim=0, **kwargs)
            return rows.T
        except Exception as error:  # noqa: BLE001 - any failure means: run eagerly
            cls.failed = True
            log.warning(
                "torch.compile of the n-link substep loop failed (%s: %s); "
                "falling back to eager execution",
                type(error).__name__,
                str(error).splitlines()[0] if str(error) else "",
            )
            return None
