"""A plain description of a kinematic tree of rigid bodies with hinge and slide joints.

The tree is a list of *joints* in topological order (a joint's parent comes before it). Every
joint carries one degree of freedom and owns a frame that moves with it; the rigid body
attached to a joint (all bodies welded to it, merged) has its mass, centre of mass and
rotational inertia given in that frame. Joint i's frame, before its own motion, sits at
``tree_translation[i]`` rotated by ``tree_rotation[i]`` in its parent's moving frame (the world
frame for roots). Its motion at coordinate q_i is a rotation by q_i − reference_i about
``axis[i]`` through the frame's origin (hinge) or a translation by (q_i − reference_i)·axis[i]
(slide). This is how MuJoCo composes a body's joints (mj_kinematics) and how URDF places a
child link at its joint, so both readers (mjcf.py, urdf.py) produce it directly.

Actuators act on joints through a transmission matrix (MuJoCo's fixed joint transmission):
force_k = gain_k · clip(ũ_k, ctrl_range_k) + bias_k · (1, length_k, velocity_k), clipped to
force_range_k, with length = gear·q and velocity = gear·q̇ of the actuator's joint; the joint
torques are τ = Σ_k gear_k force_k on that joint. Passive forces are −damping·q̇ and
−stiffness·(q − spring_reference); armature adds to the diagonal of the mass matrix.
Contacts, joint limits and other constraints are not part of the description.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

JOINT_TYPES = ("hinge", "slide")


@dataclass(frozen=True)
class RigidBodyModel:
    """A kinematic tree of hinge and slide joints with their bodies, passive terms and actuators.

    All tensors are float64 on the CPU; `RigidBodyDynamics` casts them once to its dtype and
    device. n = number of joints (degrees of freedom), k = number of actuators.

    Attributes:
        source: the file the model was read from (named in error messages).
        joint_names: n names.
        parent: n parent joint indices, −1 for a joint on the world; parent[i] < i.
        joint_type: n entries of "hinge" or "slide".
        tree_rotation: (n, 3, 3), joint frame before motion in the parent's moving frame.
        tree_translation: (n, 3), its origin in the parent's moving frame, in m.
        axis: (n, 3) unit axes in the joint's own frame.
        reference: (n,) coordinate of zero motion (MuJoCo's qpos0).
        mass: (n,) kg of the body moving with each joint (0 for a massless intermediate frame).
        com: (n, 3) its centre of mass in the joint frame, m.
        inertia: (n, 3, 3) its rotational inertia about the centre of mass, joint frame, kg·m².
        damping: (n,) viscous damping, N·m·s (hinge) or N·s/m (slide).
        armature: (n,) rotor inertia added to the mass matrix diagonal.
        stiffness: (n,) joint spring stiffness.
        spring_reference: (n,) spring rest coordinate.
        actuator_names: k names.
        gear: (k, n) transmission: actuator force to joint torque; one nonzero per row.
        gain: (k,) force per unit control.
        bias: (k, 3) affine bias terms (constant, ·length, ·velocity); zeros for a motor.
        ctrl_range: (k, 2) control clip [low, high]; ±inf where the control is not limited.
        force_range: (k, 2) force clip; ±inf where unlimited.
        gravity: (3,) gravitational acceleration in the world frame, m/s².
    """

    source: str
    joint_names: tuple[str, ...]
    parent: tuple[int, ...]
    joint_type: tuple[str, ...]
    tree_rotation: torch.Tensor
    tree_translation: torch.Tensor
    axis: torch.Tensor
    reference: torch.Tensor
    mass: torch.Tensor
    com: torch.Tensor
    inertia: torch.Tensor
    damping: torch.Tensor
    armature: torch.Tensor
    stiffness: torch.Tensor
    spring_reference: torch.Tensor
    actuator_names: tuple[str, ...]
    gear: torch.Tensor
    gain: torch.Tensor
    bias: torch.Tensor
    ctrl_range: torch.Tensor
    force_range: torch.Tensor
    gravity: torch.Tensor

    def __post_init__(self) -> None:
        _check(self)

    @property
    def num_joints(self) -> int:
        """n, the number of degrees of freedom."""
        return len(self.joint_names)

    @property
    def num_actuators(self) -> int:
        """k, the number of controls."""
        return len(self.actuator_names)

    def ancestors(self) -> torch.Tensor:
        """A[i, j] = 1 where joint j is joint i or one of its ancestors, shape (n, n), float64."""
        n = self.num_joints
        table = torch.zeros(n, n, dtype=torch.float64)
        for i, p in enumerate(self.parent):
            if p >= 0:
                table[i] = table[p]
            table[i, i] = 1.0
        return table


def _check(model: RigidBodyModel) -> None:
    """Shapes, finiteness and physical sense of every field; ValueError naming the file."""
    n, k, src = len(model.joint_names), len(model.actuator_names), model.source

    def fail(what: str) -> None:
        raise ValueError(f"{src}: {what}")

    if n == 0:
        fail("the model has no hinge or slide joint")
    if len(model.parent) != n or len(model.joint_type) != n:
        fail(f"parent and joint_type need {n} entries")
    for i, (p, kind) in enumerate(zip(model.parent, model.joint_type, strict=True)):
        if not -1 <= p < i:
            fail(f"joint {model.joint_names[i]!r} has parent {p}; parents must come first")
        if kind not in JOINT_TYPES:
            fail(f"joint {model.joint_names[i]!r} has type {kind!r}; expected one of {JOINT_TYPES}")
    shapes = {
        "tree_rotation": (n, 3, 3), "tree_translation": (n, 3), "axis": (n, 3),
        "reference": (n,), "mass": (n,), "com": (n, 3), "inertia": (n, 3, 3),
        "damping": (n,), "armature": (n,), "stiffness": (n,), "spring_reference": (n,),
        "gear": (k, n), "gain": (k,), "bias": (k, 3), "ctrl_range": (k, 2),
        "force_range": (k, 2), "gravity": (3,),
    }  # fmt: skip
    for name, shape in shapes.items():
        value = getattr(model, name)
        if not isinstance(value, torch.Tensor) or value.dtype != torch.float64:
            fail(f"{name} must be a float64 tensor")
        if tuple(value.shape) != shape:
            fail(f"{name} must have shape {shape}, got {tuple(value.shape)}")
        finite = value[value.abs() != math.inf] if name.endswith("_range") else value
        if not torch.isfinite(finite).all():
            fail(f"{name} must be finite, got {value.tolist()}")
    names = model.joint_names
    norms = model.axis.norm(dim=-1)
    for i in torch.nonzero((norms - 1.0).abs() > 1e-9).flatten().tolist():
        fail(f"joint {names[i]!r} has axis {model.axis[i].tolist()}, not of unit length")
    for name in ("mass", "damping", "armature", "stiffness"):
        for i in torch.nonzero(getattr(model, name) < 0).flatten().tolist():
            fail(f"joint {names[i]!r} has {name} {getattr(model, name)[i].item()} < 0")
    eig = torch.linalg.eigvalsh(0.5 * (model.inertia + model.inertia.mT))
    asym = (model.inertia - model.inertia.mT).abs().amax(dim=(-2, -1))
    scale = model.inertia.abs().amax(dim=(-2, -1)).clamp_min(1e-300)
    for i in torch.nonzero((eig[:, 0] < -1e-12 * scale) | (asym > 1e-9 * scale)).flatten():
        fail(f"the body of joint {names[i]!r} has inertia {model.inertia[i].tolist()}, "
             "not symmetric positive semidefinite")  # fmt: skip
    for name in ("ctrl_range", "force_range"):
        bad = torch.nonzero(getattr(model, name)[:, 0] > getattr(model, name)[:, 1]).flatten()
        for i in bad.tolist():
            fail(f"actuator {model.actuator_names[i]!r} has {name} "
                 f"{getattr(model, name)[i].tolist()} with low > high")  # fmt: skip


def rotation_from_quaternion(quat: torch.Tensor) -> torch.Tensor:
    """The rotation matrix of a quaternion (w, x, y, z), normalised first; shape (4,) → (3, 3)."""
    w, x, y, z = (quat / quat.norm()).tolist()
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=torch.float64,
    )


def _about_point(mass: float, com: torch.Tensor) -> torch.Tensor:
    """m (|c|² 1 − c cᵀ): the parallel-axis term of a point mass m at c, shape (3, 3)."""
    return mass * (com.dot(com) * torch.eye(3, dtype=torch.float64) - torch.outer(com, com))


class TreeBuilder:
    """Collects joints and the bodies welded to them into a `RigidBodyModel` (for the readers).

    Args:
        source: the file being read, for error messages.
    """

    def __init__(self, source: str) -> None:
        self.source = source
        self._joints: list[dict] = []
        self._bodies: list[list[torch.Tensor | float]] = []  # per joint: m, Σ m c, Σ I about 0
        self._actuators: list[dict] = []

    def add_joint(
        self, *, name: str, parent: int, joint_type: str, rotation: torch.Tensor,
        translation: torch.Tensor, axis: torch.Tensor, reference: float = 0.0,
        damping: float = 0.0, armature: float = 0.0, stiffness: float = 0.0,
        spring_reference: float = 0.0,
    ) -> int:  # fmt: skip
        """Append a joint (fields as `RigidBodyModel`); returns its index."""
        axis = torch.as_tensor(axis, dtype=torch.float64)
        norm = axis.norm().item()
        if not norm > 0:
            raise ValueError(f"{self.source}: joint {name!r} has a zero axis")
        self._joints.append({
            "name": name, "parent": parent, "type": joint_type,
            "rotation": torch.as_tensor(rotation, dtype=torch.float64),
            "translation": torch.as_tensor(translation, dtype=torch.float64),
            "axis": axis / norm, "reference": reference, "damping": damping,
            "armature": armature, "stiffness": stiffness, "spring_reference": spring_reference,
        })  # fmt: skip
        self._bodies.append(
            [0.0, torch.zeros(3, dtype=torch.float64), torch.zeros(3, 3, dtype=torch.float64)]
        )
        return len(self._joints) - 1

    def add_body(
        self, joint: int, *, mass: float, com: torch.Tensor, inertia: torch.Tensor,
        rotation: torch.Tensor, translation: torch.Tensor,
    ) -> None:  # fmt: skip
        """Weld a body to a joint's frame (dropped for joint −1, the world).

        Args:
            joint: the joint whose frame the body moves with.
            mass, com, inertia: the body's mass, centre of mass and inertia about it, in the
                body's own frame.
            rotation, translation: the body's frame in the joint's frame.
        """
        if joint < 0 or mass == 0.0:
            return
        com_j = rotation @ com + translation
        inertia_j = rotation @ inertia @ rotation.T
        body = self._bodies[joint]
        body[0] += mass
        body[1] = body[1] + mass * com_j
        body[2] = body[2] + inertia_j + _about_point(mass, com_j)

    def add_actuator(
        self, *, name: str, joint: int, gear: float = 1.0, gain: float = 1.0,
        bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
        ctrl_range: tuple[float, float] = (-math.inf, math.inf),
        force_range: tuple[float, float] = (-math.inf, math.inf),
    ) -> None:  # fmt: skip
        """Append an actuator on a joint (fields as `RigidBodyModel`)."""
        self._actuators.append({
            "name": name, "joint": joint, "gear": gear, "gain": gain, "bias": bias,
            "ctrl_range": ctrl_range, "force_range": force_range,
        })  # fmt: skip

    def build(self, gravity: torch.Tensor) -> RigidBodyModel:
        """The checked model."""
        joints, n = self._joints, len(self._joints)
        if n == 0:
            raise ValueError(f"{self.source}: the model has no hinge or slide joint")
        masses, coms, inertias = [], [], []
        for mass, moment, about_origin in self._bodies:
            com = moment / mass if mass > 0 else torch.zeros(3, dtype=torch.float64)
            masses.append(float(mass))
            coms.append(com)
            inertias.append(about_origin - _about_point(float(mass), com))
        gear = torch.zeros(len(self._actuators), n, dtype=torch.float64)
        for row, actuator in enumerate(self._actuators):
            gear[row, actuator["joint"]] = actuator["gear"]

        def column(key: str) -> torch.Tensor:
            return torch.tensor([j[key] for j in joints], dtype=torch.float64)

        def rows(key: str, items: list[dict]) -> torch.Tensor:
            return torch.tensor([a[key] for a in items], dtype=torch.float64).reshape(
                len(items), -1
            )

        acts = self._actuators
        return RigidBodyModel(
            source=self.source,
            joint_names=tuple(j["name"] for j in joints),
            parent=tuple(j["parent"] for j in joints),
            joint_type=tuple(j["type"] for j in joints),
            tree_rotation=torch.stack([j["rotation"] for j in joints]),
            tree_translation=torch.stack([j["translation"] for j in joints]),
            axis=torch.stack([j["axis"] for j in joints]),
            reference=column("reference"),
            mass=torch.tensor(masses, dtype=torch.float64),
            com=torch.stack(coms),
            inertia=torch.stack(inertias),
            damping=column("damping"),
            armature=column("armature"),
            stiffness=column("stiffness"),
            spring_reference=column("spring_reference"),
            actuator_names=tuple(a["name"] for a in acts),
            gear=gear,
            gain=rows("gain", acts).reshape(len(acts)),
            bias=rows("bias", acts).reshape(len(acts), 3),
            ctrl_range=rows("ctrl_range", acts).reshape(len(acts), 2),
            force_range=rows("force_range", acts).reshape(len(acts), 2),
            gravity=torch.as_tensor(gravity, dtype=torch.float64).reshape(3).clone(),
        )
