"""Torch-native batched rigid-body dynamics of kinematic trees read from MJCF or URDF.

`load_model` reads a file into a plain `RigidBodyModel`; `RigidBodyDynamics` steps it as a
`Dynamics`; forward.py holds the batched kinematics and dynamics as pure functions.
"""

from .dynamics import RigidBodyDynamics, load_model
from .forward import TreeTensors, forward_dynamics, joint_torque, kinematics, mass_matrix_and_bias
from .mjcf import from_mjmodel, load_mjcf
from .model import RigidBodyModel
from .urdf import load_urdf

__all__ = [
    "RigidBodyDynamics",
    "RigidBodyModel",
    "TreeTensors",
    "forward_dynamics",
    "from_mjmodel",
    "joint_torque",
    "kinematics",
    "load_mjcf",
    "load_model",
    "load_urdf",
    "mass_matrix_and_bias",
]
