"""Training: the loop (`Trainer`), the run on disk (`persistence`), what runs around it (`callbacks`)."""

from pireps_torch.training.callbacks import (
    Callback,
    CheckpointCallback,
    EvaluationCallback,
    FunctionCallback,
    HParamsCallback,
    ProgressCallback,
    SwingUpPictureCallback,
)
from pireps_torch.training.faults import TrainingFailed
from pireps_torch.training.loop import Trainer
from pireps_torch.training.persistence import RunState

__all__ = [
    "Callback",
    "CheckpointCallback",
    "EvaluationCallback",
    "FunctionCallback",
    "HParamsCallback",
    "ProgressCallback",
    "RunState",
    "SwingUpPictureCallback",
    "Trainer",
    "TrainingFailed",
]
