"""The training loop's old address: `Trainer` and `TrainingFailed` live in `pireps_torch.training`."""

from pireps_torch.training import Trainer, TrainingFailed

# MERGE: core's pireps_torch.compatibility replaces this re-export of today's copy
from pireps_torch.training.compatibility_shim import check_compatible

__all__ = ["Trainer", "TrainingFailed", "check_compatible"]
