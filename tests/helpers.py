"""What several test modules share: composing the project's Hydra config (conf/)."""

from __future__ import annotations

from hydra import compose, initialize_config_module

# Model-based PI-REPS on a short linear-quadratic task: few real rollouts, 200 virtual ones.
MODEL_BASED_LQ = (
    "task=linear_quadratic",
    "task.horizon=12",
    "eval_samples=16",
    "eval_every=2",
    "progress=false",
    "algorithm=pireps_model_based",
    "algorithm.initial_rollouts=10",
    "algorithm.rollouts_per_iteration=4",
    "algorithm.pireps.num_samples=200",
)


def compose_config(*overrides: str, hydra: bool = False):
    """The composed ``config`` with ``overrides``; ``hydra`` also returns the hydra node."""
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=hydra)


def interrupt_then_resume(cfg, run_dir, *, after: int) -> tuple[dict, dict]:
    """Run ``cfg`` in ``run_dir``, stop it with Ctrl-C after iteration ``after``, run it again
    in place (resume=auto: from its last checkpoint).

    Returns:
        The interrupted run's metrics.json and the second run's summary.
    """
    import json

    import pytest

    from pireps_torch.cli import make_trainer

    def interrupt(iteration, metrics):
        if iteration == after:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        make_trainer(cfg, run_dir).run(callback=interrupt)
    interrupted = json.loads((run_dir / "metrics.json").read_text())
    return interrupted, make_trainer(cfg, run_dir).run()
