"""Policies: the `Policy` protocol, its optional capabilities and its families (linear-Gaussian,
MLP, Gaussian mixture) on the shared `GaussianPolicy` base."""

from pireps_torch.policies.base import (
    HasExplorationCovariance,
    HasFeedbackGains,
    HasStepMeans,
    Policy,
    fit_generator,
    require_capability,
)
from pireps_torch.policies.gaussian import GaussianPolicy
from pireps_torch.policies.linear_gaussian import LinearGaussianPolicy
from pireps_torch.policies.mixture import MixturePolicy
from pireps_torch.policies.mlp import MLPPolicy

__all__ = [
    "GaussianPolicy",
    "HasExplorationCovariance",
    "HasFeedbackGains",
    "HasStepMeans",
    "LinearGaussianPolicy",
    "MLPPolicy",
    "MixturePolicy",
    "Policy",
    "fit_generator",
    "require_capability",
]
