"""The cart-pole example (examples/cartpole/): its dynamics, and training it from Python and
through ``pireps-train`` with a search path, at toy size; the sweep tools show its figures."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "cartpole"
FIGURES = ("eval/upright_error", "eval/success_rate", "eval/cart_offset")
# Toy size: a few seconds per run.
TOY = {"iterations": 2, "num_samples": 40, "eval_every": 1, "eval_samples": 20}


def _module(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module  # dataclasses and pickling look a module up by name
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def example():
    sys.path.insert(0, str(EXAMPLE))  # how the script itself finds cartpole.py
    try:
        yield _module(EXAMPLE / "cartpole.py"), _module(EXAMPLE / "train.py")
    finally:
        sys.path.remove(str(EXAMPLE))


def _energy(dynamics, x: torch.Tensor) -> torch.Tensor:
    """Kinetic plus potential energy of cart-pole states (..., 4)."""
    M, m, length, g = dynamics.cart_mass, dynamics.pole_mass, dynamics.pole_length, dynamics.gravity
    _, theta, p_dot, theta_dot = x.unbind(-1)
    kinetic = 0.5 * (M + m) * p_dot**2 + m * length * torch.cos(theta) * p_dot * theta_dot
    kinetic = kinetic + 0.5 * m * length**2 * theta_dot**2
    return kinetic + m * g * length * torch.cos(theta)


def test_the_cartpole_is_a_task_its_dynamics_saturate_and_conserve_energy(example):
    from pireps_torch.dynamics import Dynamics
    from pireps_torch.tasks import Task

    cartpole, _ = example
    task = cartpole.CartPoleTask()
    assert isinstance(task, Task) and isinstance(task.dynamics, Dynamics)
    x = task.initial_state(64, torch.Generator().manual_seed(0))
    assert x.shape == (64, 4) and x.dtype == torch.float64
    assert (x[:, 1] - math.pi).abs().max() <= 0.05
    # The force limit acts inside F on the total control.
    huge = torch.full((64, 1), 1e3, dtype=torch.float64)
    limit = torch.full((64, 1), 20.0, dtype=torch.float64)
    assert torch.equal(task.dynamics.step(0, x, huge), task.dynamics.step(0, x, limit))
    assert torch.equal(task.saturate(-huge), -limit)
    # Without friction and force the energy is conserved, to the integrator's first order.
    free = cartpole.CartPoleDynamics(
        cart_mass=1.0,
        pole_mass=0.5,
        pole_length=0.6,
        force_limit=20.0,
        cart_friction=0.0,
        pole_friction=0.0,
        dt=0.05,
        substeps=100,
    )
    state = x.clone()
    state[:, 1] = 1.0  # released from 1 rad: a full swing
    start = _energy(free, state)
    for t in range(20):
        state = free.step(t, state, torch.zeros(64, 1, dtype=torch.float64))
    drift = (_energy(free, state) - start).abs().max() / (2 * 0.5 * 9.81 * 0.6)
    assert drift < 1e-2, drift
    # Upright and at rest is the best state: the reward is zero there and negative elsewhere.
    states = torch.zeros(task.horizon + 1, 2, 4, dtype=torch.float64)
    states[:, 1, 1] = 0.3
    reward = task.reward(states)
    assert reward.shape == (task.horizon + 1, 2) and reward[:, 0].abs().max() == 0
    assert (reward[-task.reward_steps :, 1] < 0).all() and (
        reward[: -task.reward_steps, 1] == 0
    ).all()


def test_the_example_trains_from_python_and_reloads_its_policy(example, tmp_path, capsys):
    _, train = example
    run = tmp_path / "python"
    args = [
        "--output-dir",
        str(run),
        "--iterations",
        str(TOY["iterations"]),
        "--num-samples",
        str(TOY["num_samples"]),
        "--eval-every",
        "1",
        "--eval-samples",
        str(TOY["eval_samples"]),
    ]
    assert train.main(args) == 0
    out = capsys.readouterr().out
    assert "completed: 2 iterations" in out and "eval/upright_error" in out
    summary = json.loads((run / "metrics.json").read_text())
    assert summary["status"] == "completed"
    assert all(math.isfinite(summary["final"][k]) for k in FIGURES)
    states = train.swing_up(run)
    assert states.shape == (81, 4) and torch.isfinite(states).all()


@pytest.fixture(scope="module")
def cli_sweep(tmp_path_factory):
    """The README's command at toy size: two seeds of the cart-pole through pireps-train."""
    sweep = tmp_path_factory.mktemp("cartpole") / "sweep"
    # The console script of this interpreter's install, else the one on PATH, else its module.
    beside = Path(sys.executable).with_name("pireps-train")
    script = str(beside) if beside.exists() else shutil.which("pireps-train")
    command = [script] if script else [sys.executable, "-m", "pireps_torch.cli"]
    command += [
        "--multirun",
        "hydra.searchpath=[file://examples/cartpole/conf]",
        "+experiment=cartpole",
        "seed=0,1",
        f"iterations={TOY['iterations']}",
        f"algorithm.num_samples={TOY['num_samples']}",
        "eval_every=1",
        f"eval_samples={TOY['eval_samples']}",
        "progress=false",
        f"hydra.sweep.dir={sweep}",
    ]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            filter(None, ["examples/cartpole", os.environ.get("PYTHONPATH")])
        ),
    }
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return sweep


def test_the_example_trains_from_the_cli_like_from_python(cli_sweep, example, tmp_path):
    jobs = sorted(p for p in cli_sweep.iterdir() if p.is_dir())
    assert [j.name for j in jobs] == ["0", "1"]
    cli = json.loads((jobs[0] / "metrics.json").read_text())
    assert (
        cli["status"] == "completed"
        and cli["config"]["task"]["_target_"] == "cartpole.CartPoleTask"
    )
    # The same task, policy, algorithm and seed from Python give the same run.
    _, train = example
    summary = train.train_cartpole(output_dir=tmp_path / "python", **TOY)
    assert {k: summary["final"][k] for k in FIGURES} == {k: cli["final"][k] for k in FIGURES}


def test_the_sweep_tools_show_the_tasks_own_figures(cli_sweep, capsys, tmp_path):
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        summarize = _module(ROOT / "tools" / "summarize_sweep.py")
        plot = _module(ROOT / "tools" / "plot_experiment.py")
    finally:
        sys.path.remove(str(ROOT / "tools"))
    assert summarize.main([str(cli_sweep), "--format", "json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["seed"] for r in rows] == ["0", "1"]
    for row in rows:
        assert list(row)[list(row).index("iteration") + 1 :][:5] == [
            *FIGURES,
            "eval/return",
            "eval/pi_objective",
        ]
        assert all(math.isfinite(float(row[k])) for k in FIGURES)

    out = tmp_path / "plot"
    assert plot.main([str(cli_sweep), "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| upright error | success rate | cart offset |" in table and "nan" not in table
    (curve,) = json.loads(out.with_suffix(".json").read_text())
    assert curve["seeds"] == 2 and all(math.isfinite(curve[k][0]) for k in FIGURES)
    assert len(curve["iterations_to_success"]) == 2
