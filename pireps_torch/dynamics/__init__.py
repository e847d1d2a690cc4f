"""Batched discrete-time systems: the `Dynamics` protocol and its implementations."""

from .base import Dynamics
from .learned import LearnedLinearDynamics, LinearModels, fit_linear_models
from .linear import LinearGaussianDynamics
from .nlink import NLinkPendulum

__all__ = [
    "Dynamics",
    "LearnedLinearDynamics",
    "LinearGaussianDynamics",
    "LinearModels",
    "NLinkPendulum",
    "fit_linear_models",
]
