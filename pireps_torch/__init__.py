"""pireps_torch: policy search for path-integral control (PI-REPS) in PyTorch."""

from pireps_torch.algorithms import PIREPS, solve_dual
from pireps_torch.evaluation import evaluate
from pireps_torch.policies import LinearGaussianPolicy, MixturePolicy, MLPPolicy, Policy
from pireps_torch.rollout import Trajectories, rollout
from pireps_torch.tasks import LinearQuadraticTask, ObstacleTask, SwingUpTask, Task

__version__ = "0.1.0"

__all__ = [
    "PIREPS",
    "LinearGaussianPolicy",
    "LinearQuadraticTask",
    "MLPPolicy",
    "MixturePolicy",
    "ObstacleTask",
    "Policy",
    "SwingUpTask",
    "Task",
    "Trajectories",
    "evaluate",
    "rollout",
    "solve_dual",
]
