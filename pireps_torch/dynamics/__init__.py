"""Batched discrete-time systems: the `Dynamics` protocol and its implementations."""

from .base import Dynamics
from .linear import LinearGaussianDynamics
from .nlink import NLinkPendulum

__all__ = ["Dynamics", "LinearGaussianDynamics", "NLinkPendulum"]
