"""Policies: the `Policy` protocol and its families."""

from pireps_torch.policies.base import Policy
from pireps_torch.policies.linear_gaussian import LinearGaussianPolicy

__all__ = ["LinearGaussianPolicy", "Policy"]
