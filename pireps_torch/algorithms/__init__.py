"""Policy-search algorithms: the PI-REPS dual and update, and the paper's baselines."""

from pireps_torch.algorithms.base import Algorithm
from pireps_torch.algorithms.dual import DualSolution, solve_dual
from pireps_torch.algorithms.features import quadratic_features, standardize, state_features
from pireps_torch.algorithms.pireps import PIREPS, PIREPSState
from pireps_torch.algorithms.values import path_values

__all__ = [
    "Algorithm",
    "PIREPS",
    "DualSolution",
    "PIREPSState",
    "path_values",
    "quadratic_features",
    "solve_dual",
    "standardize",
    "state_features",
]
