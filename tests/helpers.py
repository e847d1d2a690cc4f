"""What several test modules share: composing the project's Hydra config (conf/), a tiny
training problem, and a linear-quadratic task with coupled states and controls."""

from __future__ import annotations

from hydra import compose, initialize_config_module

from pireps_torch.tasks.linear_quadratic import LinearQuadraticTask, double_integrator


def tiny_run_parts():
    """(task, policy, algorithm) of a run that takes well under a second: the double
    integrator with 12 steps, a linear-Gaussian policy, PI-REPS with 48 samples."""
    from pireps_torch.algorithms import PIREPS
    from pireps_torch.policies import LinearGaussianPolicy

    task = double_integrator(horizon=12)
    policy = LinearGaussianPolicy(
        horizon=task.horizon, state_dim=task.state_dim, action_dim=task.action_dim
    )
    return task, policy, PIREPS(num_samples=48)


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


def energy_acrobot():
    """conf/task/acrobot.yaml (one MuJoCo thread) scored by its energy against the upright
    pose's (energy_target at both joints 0, weight 1)."""
    from pireps_torch.cli import build

    overrides = ("task.energy_target={shoulder: 0.0, elbow: 0.0}", "task.energy_weight=1.0")
    return build(compose_config("task=acrobot", "task.nthread=1", *overrides))["task"]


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


COUPLED_DT = 0.1


def coupled_oscillators(**overrides) -> LinearQuadraticTask:
    """Two damped masses on coupled springs (positions, velocities), each control acting on
    both masses, a state cost with cross terms: no block of A, B or Q is diagonal (4 states,
    2 controls, 20 steps of dt = 0.1). ``overrides``: more `LinearQuadraticTask` arguments."""
    dt = COUPLED_DT
    A = [
        [1.0, 0.0, dt, 0.0],
        [0.0, 1.0, 0.0, dt],
        [-0.5 * dt, 0.3 * dt, 1.0 - 0.1 * dt, 0.0],
        [0.3 * dt, -0.8 * dt, 0.0, 1.0 - 0.05 * dt],
    ]
    h = dt * dt
    B = [[0.5 * h, 0.1 * h], [-0.05 * h, 0.4 * h], [dt, 0.2 * dt], [-0.1 * dt, 0.8 * dt]]
    Q = [[20.0, 2.0, 0.0, 0.0], [2.0, 10.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.5], [0.0, 0.0, 0.5, 1.0]]
    return LinearQuadraticTask(
        A=A, B=B, state_cost=Q, horizon=20, dt=dt, noise_std=0.5,
        initial_mean=[1.0, -0.5, 0.0, 0.3], initial_std=0.2, **overrides,
    )  # fmt: skip
