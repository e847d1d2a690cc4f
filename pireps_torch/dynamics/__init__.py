"""Batched discrete-time systems: the `Dynamics` protocol and its implementations."""

from .base import Dynamics, HasAngles, HasJointPositions
from .ensemble import EnsembleDynamics, MLPEnsemble, fit_ensemble
from .learned import LearnedLinearDynamics, LinearModels, ModelDynamics, fit_linear_models
from .linear import LinearGaussianDynamics
from .nlink import NLinkPendulum
from .rigid_body import RigidBodyDynamics, RigidBodyModel

__all__ = [
    "Dynamics",
    "EnsembleDynamics",
    "HasAngles",
    "HasJointPositions",
    "LearnedLinearDynamics",
    "LinearGaussianDynamics",
    "LinearModels",
    "MLPEnsemble",
    "ModelDynamics",
    "NLinkPendulum",
    "RigidBodyDynamics",
    "RigidBodyModel",
    "fit_ensemble",
    "fit_linear_models",
]
