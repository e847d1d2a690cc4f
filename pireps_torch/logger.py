"""One object owns every sink of a run: TensorBoard scalars and hparams, the metrics.json history."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as hparams_summary

TAG_GROUPS = ("train", "eval", "dual", "policy", "model", "time")

HParamValue = int | float | str


class RunLogger:
    """Writes scalars to TensorBoard under ``log_dir`` and keeps a JSON-able history.

    Tags are grouped ``train/…``, ``eval/…``, ``dual/…``, ``policy/…``, ``time/…``.

    Args:
        log_dir: the run's output directory; TensorBoard events go to ``log_dir/tb``.
        history: the history of an earlier session of this run (a resumed run continues it).
        purge_step: when continuing in the same directory, the first step this session
            writes; TensorBoard hides every event an earlier session wrote at this step or
            later, so a step logged before a crash and again after the resume shows once.
    """

    def __init__(
        self,
        *,
        log_dir: str | os.PathLike,
        history: list[dict[str, float]] | None = None,
        purge_step: int | None = None,
    ) -> None:
        self.log_dir = Path(log_dir)
        self.tensorboard_dir = self.log_dir / "tb"
        self.writer = SummaryWriter(log_dir=str(self.tensorboard_dir), purge_step=purge_step)
        self.history: list[dict[str, float]] = [dict(row) for row in history or []]

    def log(self, step: int, metrics: dict[str, float]) -> None:
        """Record scalars for one iteration; each tag must be ``group/name``."""
        self._write(step, metrics)
        self.history.append({"iteration": step, **metrics})

    def _write(self, step: int, metrics: Mapping[str, float]) -> None:
        for tag, value in metrics.items():
            if tag.split("/", 1)[0] not in TAG_GROUPS:
                raise ValueError(f"tag {tag!r} must start with one of {TAG_GROUPS}")
            self.writer.add_scalar(tag, value, step)

    def replay(self) -> None:
        """Write the inherited history to TensorBoard (a run continued in a new directory)."""
        for row in self.history:
            self._write(int(row["iteration"]), {k: v for k, v in row.items() if k != "iteration"})

    def log_hparams(self, hparams: Mapping[str, HParamValue], metric_tags: list[str]) -> None:
        """Record the run's settings for TensorBoard's HParams tab, in this run's own events.

        ``SummaryWriter.add_hparams`` would open a second run per call; writing the summaries
        into the run's own file instead makes each run one row, whose metric columns are the
        latest values of the scalars ``metric_tags``.
        """
        experiment, session_start, _ = hparams_summary(dict(hparams), dict.fromkeys(metric_tags, 0.0))
        writer = self.writer._get_file_writer()
        writer.add_summary(experiment)
        writer.add_summary(session_start)

    def log_image(self, tag: str, image: Any, step: int) -> None:
        """An RGB image (H, W, 3), uint8, e.g. the rendered swing-up of the final policy."""
        if tag.split("/", 1)[0] not in TAG_GROUPS:
            raise ValueError(f"tag {tag!r} must start with one of {TAG_GROUPS}")
        self.writer.add_image(tag, image, step, dataformats="HWC")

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


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, HParamValue]:
    """``{"algorithm": {"kl_bound": 0.9}}`` → ``{"algorithm.kl_bound": 0.9}``.

    Numbers and strings stay as they are; booleans, None and lists become strings, so every
    value is one TensorBoard's HParams tab (and a sweep table) can show and compare.
    """
    flat: dict[str, HParamValue] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_config(value, prefix=f"{name}."))
        elif isinstance(value, bool) or value is None:
            flat[name] = str(value).lower() if value is not None else "null"
        elif isinstance(value, (int, float, str)):
            flat[name] = value
        else:
            flat[name] = json.dumps(value, default=str)
    return flat


def _finite(obj: Any) -> Any:
    """JSON has no NaN/Inf: write them as strings so the file stays valid."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj
