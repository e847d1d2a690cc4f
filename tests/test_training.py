"""The training package: the one-call API, the callbacks' hook points, what the loop imports.

Runs are tiny (the double integrator, 12 steps, 48 samples): well under a second each.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from helpers import tiny_run_parts
from hydra import initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.types import RunMode

from pireps_torch.api import train
from pireps_torch.checkpoint import load_checkpoint, load_policy
from pireps_torch.cli import _sweep_jobs
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.training import Callback, Trainer

SELF_DESCRIBING = hasattr(LinearGaussianPolicy, "constructor_arguments")


# Tiny problems run fastest on one thread (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_math_thread")


def _parts():
    return tiny_run_parts()


def test_train_in_one_call_writes_the_run(tmp_path):
    task, policy, algorithm = _parts()
    summary = train(
        task, policy, algorithm, iterations=2, output_dir=tmp_path, eval_every=1, eval_samples=16
    )
    assert summary["status"] == "completed" and summary["iteration"] == 2
    assert set(summary["final"]) >= {"eval/return", "eval/pi_objective"}
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert [row["iteration"] for row in metrics["history"]] == [0, 1, 2]
    assert metrics["final"] == summary["final"]
    saved = load_checkpoint(tmp_path)
    assert saved["iteration"] == 2
    for key, value in policy.state_dict().items():
        assert torch.equal(saved["policy_state"][key], value), key


@pytest.mark.xfail(not SELF_DESCRIBING, reason="needs self-describing policies", strict=True)
def test_a_policy_trained_in_one_call_reloads_and_acts_the_same(tmp_path):
    task, policy, algorithm = _parts()
    train(task, policy, algorithm, iterations=2, output_dir=tmp_path, eval_samples=16)
    loaded = load_policy(tmp_path)
    x = task.initial_state(5, torch.Generator().manual_seed(1))
    for t in (0, task.horizon - 1):
        assert torch.equal(loaded.act(t, x), policy.act(t, x))


def test_train_resumed_in_one_call_equals_the_uninterrupted_run(tmp_path):
    task, straight, algorithm = _parts()
    train(
        task, straight, algorithm, iterations=4, output_dir=tmp_path / "straight", eval_samples=16
    )
    task, split, algorithm = _parts()
    train(task, split, algorithm, iterations=2, output_dir=tmp_path / "split", eval_samples=16)
    summary = train(
        task,
        split,
        algorithm,
        iterations=4,
        output_dir=tmp_path / "split",
        resume_from=tmp_path / "split",
        eval_samples=16,
    )
    assert summary["resumed_from"] == [2]
    for key, value in straight.state_dict().items():
        assert torch.equal(split.state_dict()[key], value), key


class Recorder(Callback):
    """Writes down each hook call: (hook, iteration, eval figures in the row, checkpoint on disk)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def on_training_start(self, trainer):
        self.calls.append(("start", trainer.state.iteration))

    def on_update_end(self, trainer, iteration, metrics):
        self.calls.append(("update", iteration, "eval/return" in metrics))

    def on_iteration_end(self, trainer, iteration, metrics):
        on_disk = (
            load_checkpoint(trainer.checkpoint_path)["iteration"]
            if trainer.checkpoint_path.exists()
            else None
        )
        self.calls.append(("iteration", iteration, "eval/return" in metrics, on_disk))

    def on_training_end(self, trainer):
        self.calls.append(("end", trainer.state.iteration))


def test_callbacks_run_after_the_trainers_own_at_each_hook(tmp_path):
    """A caller's callback sees the evaluation in the row when one was due, and the
    checkpoint of that iteration already written; iteration 0 has only on_update_end."""
    recorder = Recorder()
    seen = []
    task, policy, algorithm = _parts()
    train(
        task,
        policy,
        algorithm,
        iterations=3,
        output_dir=tmp_path,
        eval_every=2,
        eval_samples=16,
        checkpoint_every=2,
        callbacks=[recorder, lambda i, metrics: seen.append(i)],
    )
    assert recorder.calls == [
        ("start", 0),
        ("update", 0, True),
        ("update", 1, False),
        ("iteration", 1, False, None),
        ("update", 2, True),
        ("iteration", 2, True, 2),
        ("update", 3, True),
        ("iteration", 3, True, 3),  # the last iteration: evaluated, saved
        ("end", 3),
    ]
    assert seen == [1, 2, 3]


def test_an_error_in_a_callback_stops_the_run_and_is_recorded(tmp_path):
    def fail(iteration, metrics):
        if iteration == 2:
            raise RuntimeError("the callback broke")

    task, policy, algorithm = _parts()
    trainer = Trainer(
        task=task,
        policy=policy,
        algorithm=algorithm,
        output_dir=tmp_path,
        iterations=4,
        eval_samples=16,
        checkpoint_every=1,
        callbacks=[fail],
    )
    with pytest.raises(RuntimeError, match="the callback broke"):
        trainer.run()
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["status"] == "failed" and metrics["error"] == "RuntimeError: the callback broke"
    assert metrics["checkpoint_iteration"] == 2  # iteration 2's checkpoint came before the callback


def test_a_callback_of_the_wrong_kind_is_refused(tmp_path):
    task, policy, algorithm = _parts()
    with pytest.raises(TypeError, match="a callback is a Callback or a function"):
        Trainer(task=task, policy=policy, algorithm=algorithm, output_dir=tmp_path, callbacks=[3])


def test_the_loop_and_the_command_line_do_not_import_matplotlib():
    code = (
        "import sys, pireps_torch.training.loop, pireps_torch.cli, pireps_torch.api; "
        "print(sorted(m for m in sys.modules if m.startswith('matplotlib') or m == 'pireps_torch.render'))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


@pytest.mark.parametrize(
    "overrides",
    [
        ["seed=0,1,2"],
        ["seed=0,1", "algorithm.kl_bound=0.5,0.9", "iterations=5"],
        [
            "algorithm=pireps,pireps_pooled",
            "seed=range(2)",
            "seed=3,4",
        ],  # a key twice: the last wins
        ["+experiment=beyond_default"],  # the sweep is in hydra.sweeper.params
    ],
)
def test_the_jobs_of_a_multirun_are_those_hydras_basic_sweeper_runs(overrides):
    """The expansion with the public override parser agrees with Hydra's own (private) one."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = GlobalHydra.instance().hydra.compose_config(
            "config", overrides, run_mode=RunMode.MULTIRUN
        )
        ours = _sweep_jobs(cfg)
        params = cfg.hydra.sweeper.params or {}
        arguments = [f"{k}={v}" for k, v in params.items()] + list(cfg.hydra.overrides.task)
        parser = OverridesParser.create(config_loader=GlobalHydra.instance().config_loader())
        batches = BasicSweeper.split_arguments(parser.parse_overrides(arguments), None)
    assert ours == [list(job) for batch in batches for job in batch]
    assert len(ours) > 1


class KeepsAStepState(LinearGaussianPolicy):
    """Keeps the last state it sampled at (an inference tensor: made in the rollout's
    steps) and scales it in place in its fit, outside the rollout."""

    def sample(self, t, x, generator=None):
        self.last_state = x * 1.0
        return super().sample(t, x, generator)

    def fit(self, x, u_total, weights, noise_cov, **kw):
        self.last_state.mul_(0.5)
        return super().fit(x, u_total, weights, noise_cov, **kw)


def test_a_tensor_kept_from_the_rollout_steps_is_explained(tmp_path):
    task, _, algorithm = _parts()
    policy = KeepsAStepState(
        horizon=task.horizon, state_dim=task.state_dim, action_dim=task.action_dim
    )
    with pytest.raises(RuntimeError, match=r"inference_mode\(False\)") as caught:
        train(task, policy, algorithm, iterations=1, output_dir=tmp_path, eval_samples=16)
    assert "nference tensor" in str(caught.value.__cause__)  # torch's own words first
    assert "docs/custom_tasks.md" in str(caught.value)
