"""Command line: ``pireps-train`` / ``python -m pireps_torch.train`` (Hydra).

Hydra composes ``conf/`` (task, algorithm, policy, experiment groups) and this module
instantiates the components and hands them to the plain-Python `Trainer`.
"""

from __future__ import annotations

import logging
import sys
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from pireps_torch.tasks.base import resolve_dtype
from pireps_torch.trainer import Trainer, TrainingFailed
from pireps_torch.validation import ConfigError, check_int_at_least, check_positive_int

log = logging.getLogger("pireps_torch")

TOP_LEVEL_CHECKS = {
    "iterations": lambda v: check_positive_int("iterations", v),
    "eval_every": lambda v: check_positive_int("eval_every", v),
    "eval_samples": lambda v: check_int_at_least("eval_samples", v, 1),
    "checkpoint_every": lambda v: check_positive_int("checkpoint_every", v),
    "seed": lambda v: check_int_at_least("seed", v, 0),
}


def _check_device(device: str) -> None:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={device!r} but CUDA is not available here; use device=cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"device={device!r} but only {torch.cuda.device_count()} CUDA devices exist")


def _build(group: str, node: DictConfig, **kwargs: Any) -> Any:
    """Instantiate one config group; a bad value becomes a ConfigError naming ``group.key``."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as err:
        cause = err.__cause__
        if isinstance(cause, (ValueError, TypeError)):
            raise ConfigError(f"{group}.{cause}") from cause
        raise ConfigError(f"{group}: {err}") from err


def build(cfg: DictConfig) -> dict[str, Any]:
    """Check the top-level values and instantiate task, policy and algorithm (cheap, no I/O)."""
    for key, check in TOP_LEVEL_CHECKS.items():
        check(cfg[key])
    try:
        resolve_dtype(cfg.dtype)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    _check_device(cfg.device)
    task = _build("task", cfg.task)
    policy_kwargs = {
        k: v for k, v in OmegaConf.to_container(cfg.policy, resolve=True).items()
        if k not in ("_target_", "dtype", "device")
    }
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    policy_kwargs.update(dims)
    policy = _build("policy", cfg.policy, **dims)
    algorithm = _build("algorithm", cfg.algorithm)
    return {"task": task, "policy": policy, "algorithm": algorithm, "policy_kwargs": policy_kwargs}


def run(cfg: DictConfig) -> dict[str, Any]:
    """Build everything from a composed config and train; returns the run summary."""
    parts = build(cfg)
    output_dir = HydraConfig.get().runtime.output_dir
    trainer = Trainer(
        **parts, output_dir=output_dir, iterations=cfg.iterations, eval_every=cfg.eval_every,
        eval_samples=cfg.eval_samples, checkpoint_every=cfg.checkpoint_every, seed=cfg.seed,
        config=OmegaConf.to_container(cfg, resolve=True),
    )
    bar = tqdm(total=cfg.iterations, desc="PI-REPS", disable=not cfg.progress, dynamic_ncols=True)
    shown: dict[str, float] = {}

    def progress(iteration: int, metrics: dict[str, float]) -> None:
        for key in ("eval/balance_error", "eval/success_rate", "eval/return"):
            if key in metrics:
                shown[key.split("/")[1]] = metrics[key]
        shown["return"] = metrics["train/return"]
        bar.set_postfix({k: f"{v:.4g}" for k, v in shown.items()}, refresh=False)
        bar.update(1)

    try:
        summary = trainer.run(callback=progress)
    finally:
        bar.close()
    final = summary["final"]
    lines = [f"finished {cfg.iterations} iterations in {summary['wall_time_s']:.1f} s"]
    lines += [f"  {k}: {v:.6g}" for k, v in final.items() if not k.startswith("eval/time")]
    lines += [
        f"  outputs: {output_dir} (metrics.json, checkpoint.pt)",
        f"  tensorboard --logdir {summary['tensorboard_dir']}",
    ]
    print("\n".join(lines))
    return summary


@hydra.main(version_base="1.3", config_path="pkg://pireps_torch.conf", config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except ConfigError as err:
        log.error("invalid configuration: %s", err)
        sys.exit(2)
    except TrainingFailed as err:
        log.error("training failed: %s", err)
        sys.exit(3)


def main() -> None:
    """Console-script entry point (``pireps-train``)."""
    _hydra_main()


if __name__ == "__main__":
    main()
