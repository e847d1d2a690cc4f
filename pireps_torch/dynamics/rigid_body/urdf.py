"""A `RigidBodyModel` from a URDF file, read with the standard library (no MuJoCo needed).

URDF places each child link's frame at its joint's ``<origin>`` (xyz, then roll-pitch-yaw
about the fixed x, y, z axes) in the parent link's frame and moves it about or along the
joint's ``<axis>``: exactly a joint of `RigidBodyModel` (reference 0). revolute and continuous
joints are hinges, prismatic joints slides, fixed joints weld the child link to its parent;
floating and planar joints, mimic joints and joint friction are refused, naming the file and
the joint. ``<dynamics damping>`` is the joint damping; every moving joint gets a motor of gear
1 whose control is clipped to ±``<limit effort>`` where an effort limit is given. Joint
position limits are not modelled. URDF has no gravity; it is a constructor argument.
"""

from __future__ import annotations

import logging
import math
import os
import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence

import torch

from .model import RigidBodyModel, TreeBuilder

log = logging.getLogger(__name__)

_MOVING = {"revolute": "hinge", "continuous": "hinge", "prismatic": "slide"}


def _floats(
    element: ElementTree.Element | None, key: str, default: str, source: str
) -> list[float]:
    text = default if element is None else element.get(key, default)
    try:
        values = [float(v) for v in text.split()]
    except ValueError as error:
        raise ValueError(f"{source}: {key}={text!r} is not a list of numbers") from error
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{source}: {key}={text!r} must be finite")
    return values


def _origin(element: ElementTree.Element | None, source: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(rotation, translation) of an <origin> element; identity when it is absent."""
    origin = None if element is None else element.find("origin")
    xyz = _floats(origin, "xyz", "0 0 0", source)
    roll, pitch, yaw = _floats(origin, "rpy", "0 0 0", source)
    if len(xyz) != 3:
        raise ValueError(f"{source}: origin xyz needs 3 numbers, got {xyz}")
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw),
        math.sin(yaw),
    )  # fmt: skip
    rotation = torch.tensor(  # Rz(yaw) Ry(pitch) Rx(roll)
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=torch.float64,
    )
    return rotation, torch.tensor(xyz, dtype=torch.float64)


def _inertial(link: ElementTree.Element, source: str) -> dict | None:
    """Mass, centre-of-mass frame and inertia of a link's <inertial>, None without one."""
    inertial = link.find("inertial")
    if inertial is None:
        return None
    where = f"{source}: link {link.get('name')!r}"
    (mass,) = _floats(inertial.find("mass"), "value", "0", where)
    box = inertial.find("inertia")
    entries = {
        k: _floats(box, k, "0", where)[0] for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    }
    inertia = torch.tensor(
        [
            [entries["ixx"], entries["ixy"], entries["ixz"]],
            [entries["ixy"], entries["iyy"], entries["iyz"]],
            [entries["ixz"], entries["iyz"], entries["izz"]],
        ],
        dtype=torch.float64,
    )
    if mass < 0:
        raise ValueError(f"{where} has mass {mass} < 0")
    rotation, translation = _origin(inertial, source)
    return {"mass": mass, "inertia": inertia, "rotation": rotation, "translation": translation}


def load_urdf(
    path: str | os.PathLike, *, gravity: Sequence[float] = (0.0, 0.0, -9.81)
) -> RigidBodyModel:
    """Read a URDF file (see the module docstring).

    Args:
        path: the .urdf file.
        gravity: the world-frame gravitational acceleration, m/s².

    Raises:
        ValueError: the file is not a URDF tree or holds something that is not supported.
    """
    source = os.fspath(path)
    try:
        robot = ElementTree.parse(source).getroot()
    except ElementTree.ParseError as error:
        raise ValueError(f"{source}: not well-formed XML ({error})") from error
    if robot.tag != "robot":
        raise ValueError(f"{source}: the root element is <{robot.tag}>, expected <robot>")
    links = {link.get("name"): link for link in robot.findall("link")}
    children: dict[str, list[ElementTree.Element]] = {name: [] for name in links}
    has_parent = set()
    for joint in robot.findall("joint"):
        name, kind = joint.get("name"), joint.get("type")
        parent, child = joint.find("parent"), joint.find("child")
        if (
            parent is None
            or child is None
            or parent.get("link") not in links
            or child.get("link") not in links
        ):
            raise ValueError(f"{source}: joint {name!r} must name a parent and a child link of the file")  # fmt: skip
        if kind not in (*_MOVING, "fixed"):
            raise ValueError(
                f"{source}: joint {name!r} is a {kind} joint; the torch-native rigid-body "
                "dynamics support revolute, continuous, prismatic and fixed joints only"
            )
        if joint.find("mimic") is not None:
            raise ValueError(f"{source}: joint {name!r} is a mimic joint, which is not supported")
        if child.get("link") in has_parent:
            raise ValueError(f"{source}: link {child.get('link')!r} has two parent joints")
        has_parent.add(child.get("link"))
        children[parent.get("link")].append(joint)
    roots = [name for name in links if name not in has_parent]
    if len(roots) != 1:
        raise ValueError(f"{source}: expected one root link, found {roots}")

    builder = TreeBuilder(source)
    eye, zero = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    limited: list[str] = []
    # Depth-first from the root: (link, joint it moves with, its frame in that joint's frame).
    stack = [(roots[0], -1, eye, zero)]
    while stack:
        link, joint, rotation, translation = stack.pop()
        body = _inertial(links[link], source)
        if body is not None:
            _weld(builder, joint, body, rotation, translation)
        for child_joint in reversed(children[link]):
            _add_joint(builder, child_joint, joint, rotation, translation, stack, limited, source)
    if limited:
        log.warning("%s: the joint limits of %s are not modelled", source, ", ".join(limited))
    return builder.build(torch.as_tensor(gravity, dtype=torch.float64))


def _weld(
    builder: TreeBuilder, joint: int, body: dict, rotation: torch.Tensor, translation: torch.Tensor
) -> None:
    """Weld a link's inertial (principal frame at its <origin>) to the joint's frame."""
    builder.add_body(
        joint,
        mass=body["mass"],
        com=torch.zeros(3, dtype=torch.float64),
        inertia=body["inertia"],
        rotation=rotation @ body["rotation"],
        translation=rotation @ body["translation"] + translation,
    )


def _add_joint(
    builder: TreeBuilder, element: ElementTree.Element, parent: int, rotation: torch.Tensor,
    translation: torch.Tensor, stack: list, limited: list[str], source: str,
) -> None:  # fmt: skip
    """Add a URDF joint (or weld its fixed child) and push its child link onto the stack."""
    name, kind = element.get("name"), element.get("type")
    origin_rotation, origin_translation = _origin(element, source)
    rotation_c = rotation @ origin_rotation
    translation_c = rotation @ origin_translation + translation
    child = element.find("child").get("link")
    if kind == "fixed":
        stack.append((child, parent, rotation_c, translation_c))
        return
    where = f"{source}: joint {name!r}"
    dynamics = element.find("dynamics")
    (damping,) = _floats(dynamics, "damping", "0", where)
    (friction,) = _floats(dynamics, "friction", "0", where)
    if friction != 0:
        raise ValueError(f"{where} has friction {friction}; joint friction is not supported")
    limit = element.find("limit")
    (effort,) = _floats(limit, "effort", "0", where)
    if kind != "continuous" and limit is not None and (limit.get("lower") or limit.get("upper")):
        limited.append(name)
    index = builder.add_joint(
        name=name, parent=parent, joint_type=_MOVING[kind], rotation=rotation_c,
        translation=translation_c, axis=torch.tensor(_floats(element.find("axis"), "xyz", "1 0 0", where), dtype=torch.float64),
        damping=damping,
    )  # fmt: skip
    ctrl = (-effort, effort) if effort > 0 else (-math.inf, math.inf)
    builder.add_actuator(name=name, joint=index, ctrl_range=ctrl)
    stack.append(
        (child, index, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    )
