"""One object owns every sink of a run: TensorBoard scalars and the metrics.json history."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from torch.utils.tensorboard import SummaryWriter

TAG_GROUPS = ("train", "eval", "dual", "policy", "time")


class RunLogger:
    """Writes scalars to TensorBoard under ``log_dir`` and keeps a JSON-able history.

    Tags are grouped ``train/…``, ``eval/…``, ``dual/…``, ``policy/…``, ``time/…``.

    Args:
        log_dir: the run's output directory; TensorBoard events go to ``log_dir/tb``.
    """

    def __init__(self, *, log_dir: str | os.PathLike) -> None:
        self.log_dir = Path(log_dir)
        self.tensorboard_dir = self.log_dir / "tb"
        self.writer = SummaryWriter(log_dir=str(self.tensorboard_dir))
        self.history: list[dict[str, float]] = []

    def log(self, step: int, metrics: dict[str, float]) -> None:
        """Record scalars for one iteration; each tag must be ``group/name``."""
        for tag, value in metrics.items():
            if tag.split("/", 1)[0] not in TAG_GROUPS:
                raise ValueError(f"tag {tag!r} must start with one of {TAG_GROUPS}")
            self.writer.add_scalar(tag, value, step)
        self.history.append({"iteration": step, **metrics})

    def write_json(self, name: str, payload: dict[str, Any]) -> Path:
        """Atomically write ``payload`` (plus the history) to ``log_dir/name``."""
        path = self.log_dir / name
        tmp = path.with_suffix(path.suffix + ".tmp")
        with open(tmp, "w") as f:
            json.dump(_finite({**payload, "history": self.history}), f, indent=1)
        os.replace(tmp, path)
        return path

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def _finite(obj: Any) -> Any:
    """JSON has no NaN/Inf: write them as strings so the file stays valid."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj
