"""A `RigidBodyModel` from an MJCF file, compiled by MuJoCo (needed to read the file only).

MJCF's meaning (default classes, inertia inferred from geoms and meshes, angle units, frame
orientations in five notations, static-body fusion) is defined by MuJoCo's compiler, so the
compiled `mujoco.MjModel` is read rather than the XML: a second, partial MJCF compiler would
differ silently on the files it half understands. After reading, nothing needs MuJoCo.

What is read: the body tree, hinge and slide joints (axis, anchor, qpos0, damping, armature,
stiffness, spring reference), body masses, centres of mass and principal inertias, gravity,
and actuators with a joint transmission, no activation dynamics, a fixed gain and no or an
affine bias (motor, position and velocity actuators), with their gear, ctrlrange and
forcerange. What is refused, naming the file: ball and free joints, other actuators, tendons,
equality constraints, frictionloss, gravity compensation and fluid forces. What is ignored
(documented in docs/robots.md): contacts and joint limits, which the torch-native dynamics do
not model.
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any

import torch

from .model import RigidBodyModel, TreeBuilder, rotation_from_quaternion

log = logging.getLogger(__name__)


def load_mjcf(path: str | os.PathLike) -> RigidBodyModel:
    """Compile an MJCF file with MuJoCo and read it (see the module docstring).

    Raises:
        ImportError: mujoco is not installed.
        ValueError: the file holds something the torch-native dynamics do not support.
    """
    try:
        import mujoco
    except ImportError as error:
        raise ImportError(
            f"reading the MJCF file {os.fspath(path)} needs MuJoCo's compiler: pip install mujoco"
        ) from error
    return from_mjmodel(mujoco.MjModel.from_xml_path(os.fspath(path)), source=os.fspath(path))


def _tensor(values: Any) -> torch.Tensor:
    return torch.as_tensor(values, dtype=torch.float64).clone()


def _check_supported(m: Any, source: str) -> None:
    """Refuse, naming the file and the element, whatever the model cannot represent."""
    import mujoco

    def name(kind: Any, index: int) -> str:
        return mujoco.mj_id2name(m, kind, index) or f"#{index}"

    types = {int(mujoco.mjtJoint.mjJNT_HINGE): "hinge", int(mujoco.mjtJoint.mjJNT_SLIDE): "slide"}
    for j in range(m.njnt):
        if int(m.jnt_type[j]) not in types:
            kind = mujoco.mjtJoint(int(m.jnt_type[j])).name.removeprefix("mjJNT_").lower()
            raise ValueError(
                f"{source}: joint {name(mujoco.mjtObj.mjOBJ_JOINT, j)!r} is a {kind} joint; "
                "the torch-native rigid-body dynamics support hinge and slide joints only"
            )
    if m.ntendon:
        raise ValueError(f"{source}: tendons are not supported ({m.ntendon} in the model)")
    if m.neq:
        raise ValueError(f"{source}: equality constraints are not supported ({m.neq} in the model)")
    for d in range(m.nv):
        if m.dof_frictionloss[d] != 0:
            joint = name(mujoco.mjtObj.mjOBJ_JOINT, int(m.dof_jntid[d]))
            raise ValueError(f"{source}: joint {joint!r} has frictionloss, which is not supported")
    for b in range(m.nbody):
        if m.body_gravcomp[b] != 0:
            body = name(mujoco.mjtObj.mjOBJ_BODY, b)
            raise ValueError(f"{source}: body {body!r} has gravcomp, which is not supported")
    if m.opt.density != 0 or m.opt.viscosity != 0:
        raise ValueError(f"{source}: fluid forces (density, viscosity) are not supported")
    for a in range(m.nu):
        actuator = name(mujoco.mjtObj.mjOBJ_ACTUATOR, a)
        if (
            int(m.actuator_trntype[a]) != mujoco.mjtTrn.mjTRN_JOINT
            or int(m.actuator_dyntype[a]) != mujoco.mjtDyn.mjDYN_NONE
            or int(m.actuator_gaintype[a]) != mujoco.mjtGain.mjGAIN_FIXED
            or int(m.actuator_biastype[a]) not in (mujoco.mjtBias.mjBIAS_NONE, mujoco.mjtBias.mjBIAS_AFFINE)
        ):  # fmt: skip
            raise ValueError(
                f"{source}: actuator {actuator!r} is not supported: only actuators on a joint "
                "without activation dynamics, with a fixed gain and no or an affine bias "
                "(motor, position, velocity) are"
            )


def from_mjmodel(m: Any, *, source: str = "<MjModel>") -> RigidBodyModel:
    """Read a compiled `mujoco.MjModel` into a `RigidBodyModel`.

    Args:
        m: the compiled model.
        source: what to name in error messages (the file it came from).
    """
    import mujoco

    _check_supported(m, source)
    disabled = int(m.opt.disableflags)
    off = {flag: bool(disabled & int(getattr(mujoco.mjtDisableBit, flag))) for flag in (
        "mjDSBL_GRAVITY", "mjDSBL_DAMPER", "mjDSBL_SPRING", "mjDSBL_ACTUATION",
        "mjDSBL_CLAMPCTRL", "mjDSBL_LIMIT",
    )}  # fmt: skip
    builder = TreeBuilder(source)
    eye, zero = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    # Per body: the joint its frame moves with (−1: the world) and the body frame in that
    # joint's frame.
    anchor = [-1] * m.nbody
    frame = [(eye, zero)] * m.nbody
    joint_index: dict[int, int] = {}
    limited = []
    for b in range(1, m.nbody):
        rot_p, trans_p = frame[int(m.body_parentid[b])]
        rotation = rot_p @ rotation_from_quaternion(_tensor(m.body_quat[b]))
        translation = rot_p @ _tensor(m.body_pos[b]) + trans_p
        joint = anchor[int(m.body_parentid[b])]
        for j in range(int(m.body_jntadr[b]), int(m.body_jntadr[b] + m.body_jntnum[b])):
            # mj_kinematics: a joint moves the body about (or along) its axis through the anchor
            # jnt_pos in the body frame as moved by the body's earlier joints.
            pos, dof, qadr = _tensor(m.jnt_pos[j]), int(m.jnt_dofadr[j]), int(m.jnt_qposadr[j])
            joint_name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
            joint = builder.add_joint(
                name=joint_name,
                parent=joint,
                joint_type="hinge" if int(m.jnt_type[j]) == mujoco.mjtJoint.mjJNT_HINGE else "slide",
                rotation=rotation,
                translation=rotation @ pos + translation,
                axis=_tensor(m.jnt_axis[j]),
                reference=float(m.qpos0[qadr]),
                damping=0.0 if off["mjDSBL_DAMPER"] else float(m.dof_damping[dof]),
                armature=float(m.dof_armature[dof]),
                stiffness=0.0 if off["mjDSBL_SPRING"] else float(m.jnt_stiffness[j]),
                spring_reference=float(m.qpos_spring[qadr]),
            )  # fmt: skip
            joint_index[j] = joint
            rotation, translation = eye, -pos
            if m.jnt_limited[j] and not off["mjDSBL_LIMIT"]:
                limited.append(joint_name)
        anchor[b], frame[b] = joint, (rotation, translation)
        _weld(builder, m, b, joint, rotation, translation)
    if limited:
        log.warning(
            "%s: the joint limits of %s are not modelled by the torch-native dynamics",
            source, ", ".join(limited),
        )  # fmt: skip
    if not off["mjDSBL_ACTUATION"]:
        for a in range(m.nu):
            ctrl = (-math.inf, math.inf)
            if m.actuator_ctrllimited[a] and not off["mjDSBL_CLAMPCTRL"]:
                ctrl = tuple(float(v) for v in m.actuator_ctrlrange[a])
            force = (-math.inf, math.inf)
            if m.actuator_forcelimited[a]:
                force = tuple(float(v) for v in m.actuator_forcerange[a])
            bias = (0.0, 0.0, 0.0)
            if int(m.actuator_biastype[a]) == mujoco.mjtBias.mjBIAS_AFFINE:
                bias = tuple(float(v) for v in m.actuator_biasprm[a, :3])
            builder.add_actuator(
                name=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"actuator{a}",
                joint=joint_index[int(m.actuator_trnid[a, 0])],
                gear=float(m.actuator_gear[a, 0]),
                gain=float(m.actuator_gainprm[a, 0]),
                bias=bias, ctrl_range=ctrl, force_range=force,
            )  # fmt: skip
    gravity = zero if off["mjDSBL_GRAVITY"] else _tensor(m.opt.gravity)
    return builder.build(gravity)


def _weld(
    builder: TreeBuilder, m: Any, b: int, joint: int, rotation: torch.Tensor,
    translation: torch.Tensor,
) -> None:  # fmt: skip
    """Weld body b's inertia (principal axes body_iquat at body_ipos) to the joint's frame."""
    builder.add_body(
        joint,
        mass=float(m.body_mass[b]),
        com=torch.zeros(3, dtype=torch.float64),
        inertia=torch.diag(_tensor(m.body_inertia[b])),
        rotation=rotation @ rotation_from_quaternion(_tensor(m.body_iquat[b])),
        translation=rotation @ _tensor(m.body_ipos[b]) + translation,
    )
