"""The training loop's old address: `Trainer` and `TrainingFailed` live in `pireps_torch.training`."""

from pireps_torch.compatibility import check_compatible
from pireps_torch.training import Trainer, TrainingFailed

__all__ = ["Trainer", "TrainingFailed", "check_compatible"]
