"""Policies: the `Policy` protocol and its families (linear-Gaussian, MLP, Gaussian mixture)."""

from pireps_torch.policies.base import Policy, fit_generator
from pireps_torch.policies.linear_gaussian import LinearGaussianPolicy
from pireps_torch.policies.mixture import MixturePolicy
from pireps_torch.policies.mlp import MLPPolicy

__all__ = ["LinearGaussianPolicy", "MLPPolicy", "MixturePolicy", "Policy", "fit_generator"]
