"""Control tasks: dynamics, initial states, rewards, noise and evaluation."""

from pireps_torch.tasks.base import (
    HasBalanceError,
    Task,
    TaskDefaults,
    control_noise_cov,
    resolve_dtype,
    saturate_command,
)
from pireps_torch.tasks.bimodal import ObstacleTask
from pireps_torch.tasks.linear_quadratic import LinearQuadraticTask, double_integrator
from pireps_torch.tasks.robot import RobotTask
from pireps_torch.tasks.swingup import SwingUpTask
from pireps_torch.tasks.torch_native import TorchNativeRobotTask

__all__ = [
    "HasBalanceError",
    "LinearQuadraticTask",
    "ObstacleTask",
    "RobotTask",
    "SwingUpTask",
    "Task",
    "TaskDefaults",
    "TorchNativeRobotTask",
    "control_noise_cov",
    "double_integrator",
    "resolve_dtype",
    "saturate_command",
]
