"""pireps_torch: policy search for path-integral control (PI-REPS) in PyTorch.

Example:
    >>> import pireps_torch as pt
    >>> task = pt.SwingUpTask()                          # the paper's double link
    >>> policy = pt.LinearGaussianPolicy.for_task(task)
    >>> algorithm = pt.PIREPS()                          # N = 800, ε = 0.9
    >>> summary = pt.train(task, policy, algorithm, iterations=100, output_dir="runs/double_link")
    >>> policy = pt.load_policy("runs/double_link")      # built-in classes allowed
    >>> u = task.saturate(policy.act(t, x))              # the command as the system applies it
"""

from pireps_torch.startup import collection_deferred

# torch and the rest import faster without the cyclic collector's passes over what they
# create (`pireps_torch.startup`).
with collection_deferred():
    from pireps_torch.algorithms import PI2, PIREPS, Algorithm, PIREPSModelBased, solve_dual
    from pireps_torch.api import train
    from pireps_torch.checkpoint import load_policy, register_policy
    from pireps_torch.compatibility import check_compatible
    from pireps_torch.describe import describe, rebuild
    from pireps_torch.evaluation import evaluate
    from pireps_torch.policies import (
        GaussianPolicy,
        LinearGaussianPolicy,
        MixturePolicy,
        MLPPolicy,
        Policy,
    )
    from pireps_torch.rollout import Trajectories, rollout
    from pireps_torch.tasks import LinearQuadraticTask, ObstacleTask, SwingUpTask, Task
    from pireps_torch.training import Trainer, TrainingFailed

__version__ = "0.1.0"

__all__ = [
    "PI2",
    "PIREPS",
    "Algorithm",
    "GaussianPolicy",
    "LinearGaussianPolicy",
    "LinearQuadraticTask",
    "MLPPolicy",
    "MixturePolicy",
    "ObstacleTask",
    "PIREPSModelBased",
    "Policy",
    "SwingUpTask",
    "Task",
    "Trainer",
    "TrainingFailed",
    "Trajectories",
    "check_compatible",
    "describe",
    "evaluate",
    "load_policy",
    "rebuild",
    "register_policy",
    "rollout",
    "solve_dual",
    "train",
]
