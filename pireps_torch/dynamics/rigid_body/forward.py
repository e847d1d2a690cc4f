"""Batched forward kinematics and forward dynamics of a `RigidBodyModel`, as pure functions.

Forward dynamics by the composite-rigid-body algorithm and a Cholesky solve (Featherstone,
Rigid Body Dynamics Algorithms, ch. 5-6): M(q) q̈ = τ − c(q, q̇), with the bias c (Coriolis,
centrifugal, gravity) from the recursive Newton-Euler algorithm at q̈ = 0. For the small trees
of manipulators (n ≲ 12) the O(n³) solve costs less than the O(n) articulated-body
recursions would, and the whole computation is a fixed sequence of batched tensor ops.

Every spatial quantity is in world coordinates at the world origin, so the tree's sums run
as matrix products with the constant ancestor table A (A[i, j] = 1 where j is i or an
ancestor of i) instead of loops over the tree: a body's velocity is the sum of its ancestors'
joint twists, A (s q̇); the force a joint transmits is the sum over its subtree, Aᵀ f; the
composite inertia likewise. Only the forward kinematics walks the tree, once per joint.
Motion vectors are (ω, v) with v the velocity of the point at the world origin; force vectors
are (n, f) with n the moment about the origin; a spatial inertia is (m, h = m c, Ī) with Ī the
rotational inertia about the origin, so I·(ω, v) = (Ī ω + h × v, m v − h × ω).

Shapes: q, q̇, τ (B, n) → q̈ (B, n); every function computes in the dtype and device of the
constants (`TreeTensors.of`), which the inputs must share.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .model import RigidBodyModel


class TreeTensors(NamedTuple):
    """The constants of one model in one dtype and device (python tuples stay static under
    ``torch.compile``)."""

    parent: tuple[int, ...]
    is_hinge: tuple[bool, ...]
    hinge: torch.Tensor  # (n, 1), 1 for a hinge, 0 for a slide
    tree_rotation: torch.Tensor  # (n, 3, 3)
    tree_translation: torch.Tensor  # (n, 3)
    axis: torch.Tensor  # (n, 3)
    axis_skew: torch.Tensor  # (n, 3, 3), [axis]×
    axis_skew_sq: torch.Tensor  # (n, 3, 3), [axis]×²
    reference: torch.Tensor  # (n,)
    mass: torch.Tensor  # (n,)
    com: torch.Tensor  # (n, 3)
    inertia: torch.Tensor  # (n, 3, 3)
    ancestors: torch.Tensor  # (n, n)
    composite_mass: torch.Tensor  # (n,), mass of each subtree
    armature: torch.Tensor  # (n,)
    damping: torch.Tensor  # (n,)
    stiffness: torch.Tensor  # (n,)
    spring_reference: torch.Tensor  # (n,)
    gear: torch.Tensor  # (k, n)
    gain: torch.Tensor  # (k,)
    bias: torch.Tensor  # (k, 3)
    ctrl_low: torch.Tensor  # (k,)
    ctrl_high: torch.Tensor  # (k,)
    force_low: torch.Tensor  # (k,)
    force_high: torch.Tensor  # (k,)
    gravity: torch.Tensor  # (3,)

    @classmethod
    def of(cls, model: RigidBodyModel, dtype: torch.dtype, device: torch.device) -> TreeTensors:
        """The model's constants, computed in float64 and cast once."""
        axis = model.axis
        zero = torch.zeros_like(axis[:, 0])
        skew = torch.stack((
            torch.stack((zero, -axis[:, 2], axis[:, 1]), -1),
            torch.stack((axis[:, 2], zero, -axis[:, 0]), -1),
            torch.stack((-axis[:, 1], axis[:, 0], zero), -1),
        ), -2)  # fmt: skip
        ancestors = model.ancestors()
        hinge = torch.tensor([[t == "hinge"] for t in model.joint_type], dtype=torch.float64)
        values = {
            "hinge": hinge, "tree_rotation": model.tree_rotation,
            "tree_translation": model.tree_translation, "axis": axis, "axis_skew": skew,
            "axis_skew_sq": skew @ skew, "reference": model.reference, "mass": model.mass,
            "com": model.com, "inertia": model.inertia, "ancestors": ancestors,
            "composite_mass": model.mass @ ancestors, "armature": model.armature,
            "damping": model.damping, "stiffness": model.stiffness,
            "spring_reference": model.spring_reference, "gear": model.gear, "gain": model.gain,
            "bias": model.bias, "ctrl_low": model.ctrl_range[:, 0],
            "ctrl_high": model.ctrl_range[:, 1], "force_low": model.force_range[:, 0],
            "force_high": model.force_range[:, 1], "gravity": model.gravity,
        }  # fmt: skip
        cast = {k: v.to(dtype=dtype, device=device) for k, v in values.items()}
        is_hinge = tuple(t == "hinge" for t in model.joint_type)
        return cls(parent=model.parent, is_hinge=is_hinge, **cast)


def kinematics(c: TreeTensors, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World rotation, origin and axis of every joint frame.

    Args:
        q: joint coordinates, shape (B, n).

    Returns:
        rotations (B, n, 3, 3), origins (B, n, 3), axes (B, n, 3), all in the world frame.
    """
    angle = q - c.reference  # (B, n)
    sin, cos = angle.sin()[..., None, None], angle.cos()[..., None, None]
    rotations, origins, axes = [], [], []
    for i, p in enumerate(c.parent):
        if p < 0:
            rotation = c.tree_rotation[i].expand(q.shape[0], 3, 3)
            origin = c.tree_translation[i].expand(q.shape[0], 3)
        else:
            rotation = rotations[p] @ c.tree_rotation[i]
            origin = origins[p] + rotations[p] @ c.tree_translation[i]
        axis = rotation @ c.axis[i]  # (B, 3); a hinge's rotation leaves its axis fixed
        if c.is_hinge[i]:  # Rodrigues: exp(θ[a]×) = 1 + sin θ [a]× + (1 − cos θ)[a]×²
            local = torch.addcmul(c.axis_skew[i] * sin[:, i], c.axis_skew_sq[i], 1.0 - cos[:, i])
            rotation = rotation + rotation @ local
        else:
            origin = origin + axis * angle[:, i, None]
        rotations.append(rotation)
        origins.append(origin)
        axes.append(axis)
    return torch.stack(rotations, 1), torch.stack(origins, 1), torch.stack(axes, 1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.cross(a, b, dim=-1)


def _apply_inertia(
    mass: torch.Tensor, moment: torch.Tensor, rotational: torch.Tensor,
    w: torch.Tensor, v: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """I·(ω, v) = (Ī ω + h × v, m v − h × ω); shapes (..., 1), (..., 3), (..., 3, 3), (..., 3)."""
    angular = (rotational @ w[..., None]).squeeze(-1) + _cross(moment, v)
    return angular, mass * v - _cross(moment, w)


def mass_matrix_and_bias(
    c: TreeTensors, q: torch.Tensor, qd: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """M(q) with armature, and the bias c(q, q̇) of Coriolis, centrifugal and gravity forces.

    Args:
        q, qd: joint coordinates and velocities, shape (B, n).

    Returns:
        M (B, n, n) and c (B, n), so that M q̈ = τ − c for joint torques τ.
    """
    rotation, origin, axis = kinematics(c, q)
    # Joint twists s = (ω, v): (a, o × a) for a hinge through o, (0, a) for a slide.
    s_w = axis * c.hinge
    s_v = torch.lerp(axis, _cross(origin, axis), c.hinge)
    # Body inertias about the world origin.
    com = origin + (rotation @ c.com[:, :, None]).squeeze(-1)  # (B, n, 3)
    rot_inertia = rotation @ c.inertia @ rotation.mT
    mass = c.mass[:, None]  # (n, 1)
    moment = mass * com
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    about_origin = rot_inertia + mass[..., None] * (
        (com * com).sum(-1)[..., None, None] * eye - com[..., :, None] * com[..., None, :]
    )
    # Recursive Newton-Euler at q̈ = 0, the tree sums as products with A.
    table = c.ancestors
    w = torch.einsum("ij,bjk->bik", table, s_w * qd[..., None])  # body velocities
    v = torch.einsum("ij,bjk->bik", table, s_v * qd[..., None])
    sd_w = _cross(w, s_w)  # ṡ = (ω, v) ×m s
    sd_v = _cross(w, s_v) + _cross(v, s_w)
    acc_w = torch.einsum("ij,bjk->bik", table, sd_w * qd[..., None])
    acc_v = torch.einsum("ij,bjk->bik", table, sd_v * qd[..., None]) - c.gravity
    momentum_n, momentum_f = _apply_inertia(mass, moment, about_origin, w, v)
    force_n, force_f = _apply_inertia(mass, moment, about_origin, acc_w, acc_v)
    force_n = force_n + _cross(w, momentum_n) + _cross(v, momentum_f)  # + (ω, v) ×* I(ω, v)
    force_f = force_f + _cross(w, momentum_f)
    sub_n = torch.einsum("ij,bik->bjk", table, force_n)  # subtree sums Aᵀ f
    sub_f = torch.einsum("ij,bik->bjk", table, force_f)
    bias = (s_w * sub_n).sum(-1) + (s_v * sub_f).sum(-1)
    # Composite rigid bodies: M[i, j] = s_jᵀ I^c_i s_i for j an ancestor of i (or i).
    comp_moment = torch.einsum("ij,bik->bjk", table, moment)
    comp_inertia = torch.einsum("ij,bikl->bjkl", table, about_origin)
    f_n, f_f = _apply_inertia(c.composite_mass[:, None], comp_moment, comp_inertia, s_w, s_v)
    gram = s_w @ f_n.mT + s_v @ f_f.mT  # gram[j, i] = s_j · I^c_i s_i
    lower = table * gram.mT
    diagonal = torch.diagonal(lower, dim1=-2, dim2=-1)
    mass_matrix = lower + lower.mT - torch.diag_embed(diagonal - c.armature)
    return mass_matrix, bias


def joint_torque(
    c: TreeTensors, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor
) -> torch.Tensor:
    """Actuator plus passive joint torques for controls ũ (the module docstring of model.py).

    Shapes: q, qd (B, n), u (B, k) → (B, n).
    """
    ctrl = torch.minimum(torch.maximum(u, c.ctrl_low), c.ctrl_high)
    length, velocity = q @ c.gear.T, qd @ c.gear.T  # (B, k)
    force = c.gain * ctrl + c.bias[:, 0] + c.bias[:, 1] * length + c.bias[:, 2] * velocity
    force = torch.minimum(torch.maximum(force, c.force_low), c.force_high)
    passive = c.damping * qd + c.stiffness * (q - c.spring_reference)
    return force @ c.gear - passive


def forward_dynamics(
    c: TreeTensors, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor
) -> torch.Tensor:
    """q̈ = M(q)⁻¹ (τ − c(q, q̇)) for total joint torques τ (actuators and passive forces).

    Shapes: q, qd, tau (B, n) → (B, n).
    """
    mass_matrix, bias = mass_matrix_and_bias(c, q, qd)
    # The _ex form skips the check that would synchronise a GPU; M is positive definite for
    # any model whose every joint moves some mass or has armature.
    factor, _ = torch.linalg.cholesky_ex(mass_matrix)
    return torch.cholesky_solve((tau - bias)[..., None], factor).squeeze(-1)
