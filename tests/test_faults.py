"""Checks that cannot be skipped, checkpoints that are not trusted, busy and unwritable
directories, memory and disk limits.

Runs are tiny (the linear-quadratic task, 12 steps, 48 samples); only the lock test starts a
second process, because a lock between processes is the point.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from helpers import compose_config

from pireps_torch.algorithms import ScheduledPIREPS
from pireps_torch.checkpoint import CheckpointError, load_checkpoint, load_policy, write_atomically
from pireps_torch.cli import ValidateConfig, make_trainer, validate
from pireps_torch.training import TrainingFailed, resources
from pireps_torch.validation import ConfigError

LQ = (
    "task=linear_quadratic",
    "algorithm=pireps_paper",  # the checkpoint tampering below edits PIREPSState
    "task.horizon=12",
    "algorithm.num_samples=48",
    "eval_samples=16",
    "eval_every=3",
    "progress=false",
)


# Tiny problems run fastest on one thread (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_math_thread")


def _callback(capsys, *overrides: str) -> tuple[int, str]:
    """The command line's validation callback: (exit code, stderr)."""
    from hydra.core.hydra_config import HydraConfig

    cfg = compose_config(*overrides, hydra=True)
    HydraConfig.instance().set_config(cfg)
    with pytest.raises(SystemExit) as exit_info:
        ValidateConfig().on_run_start(config=cfg)
    return exit_info.value.code, capsys.readouterr().err


def _files(path: Path) -> dict[str, bytes] | None:
    if not path.exists():
        return None
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory) -> Path:
    """A run of 6 iterations with checkpoints at 3 and 6."""
    run_dir = tmp_path_factory.mktemp("base") / "run"
    make_trainer(compose_config(*LQ, "iterations=6", "checkpoint_every=3"), run_dir).run()
    return run_dir


# ---- validation cannot be skipped ---------------------------------------------------------


def test_an_unexpected_exception_in_a_check_exits_2_before_any_directory(
    tmp_path, capsys, monkeypatch
):
    def broken(**parts):
        raise RuntimeError("a check that fails in a way nobody foresaw")

    monkeypatch.setattr("pireps_torch.cli.check_compatible", broken)
    run_dir = tmp_path / "run"
    code, err = _callback(capsys, *LQ, f"hydra.run.dir={run_dir}")
    assert code == 2
    assert err.startswith(f"invalid configuration: {run_dir}: RuntimeError: a check that fails")
    assert not run_dir.exists()


def test_a_check_that_needs_the_parts_built_leaves_no_directory(tmp_path, capsys):
    run_dir = tmp_path / "run"
    code, err = _callback(
        capsys, *LQ, "algorithm=pi2_open_loop", "policy=linear_gaussian", f"hydra.run.dir={run_dir}"
    )
    assert code == 2 and "policy=linear_gaussian_open_loop" in err
    assert not run_dir.exists()


# ---- resume does not trust the file --------------------------------------------------------


def _set(key: str, value):
    def change(payload):
        *parents, last = key.split(".")
        node = payload
        for k in parents:
            node = node[k]
        node[last] = value

    return change


def _scale_cov(factor: float):
    def change(payload):
        payload["policy_state"]["cov"] = payload["policy_state"]["cov"] * factor

    return change


TAMPERED = {
    "negative iteration": (_set("iteration", -4), "iteration must be an integer >= 0, got -4"),
    "fractional iteration": (_set("iteration", 1.5), "iteration must be an integer >= 0"),
    "config removed": (
        lambda p: p.pop("config"),
        "config must be the settings the run was made with",
    ),
    "config not a mapping": (_set("config", "x"), "config must be the settings"),
    "NaN gain": (
        lambda p: p["policy_state"]["gain"].view(-1)[0].fill_(float("nan")),
        r"policy_state\['gain'\] has 1 NaN/Inf",
    ),
    "Inf covariance": (
        lambda p: p["policy_state"]["cov"].view(-1)[0].fill_(float("inf")),
        r"policy_state\['cov'\] has 1 NaN/Inf",
    ),
    "covariance not positive definite": (
        _scale_cov(-1.0),
        r"policy_state\['cov'\] is not positive definite",
    ),
    "gain of another shape": (
        lambda p: p["policy_state"].__setitem__("gain", torch.zeros(2, 1, 1, dtype=torch.float64)),
        r"policy_state\['gain'\] is torch.float64 of shape \(2, 1, 1\)",
    ),
    "gain of another dtype": (
        lambda p: p["policy_state"].__setitem__("gain", p["policy_state"]["gain"].float()),
        r"policy_state\['gain'\] is torch.float32",
    ),
    "rng state truncated": (
        lambda p: p["rng"].__setitem__("train", p["rng"]["train"][:10]),
        r"rng\['train'\] must be a generator state",
    ),
    "rng state not a tensor": (
        lambda p: p["rng"].__setitem__("eval", 3),
        r"rng\['eval'\] must be a generator state",
    ),
    "history with a gap": (
        lambda p: p["history"].pop(2),
        "history must have one row per iteration 0 … 6",
    ),
    "history value not a number": (
        lambda p: p["history"][1].__setitem__("train/return", "x"),
        "history row 1: 'train/return' must be a number",
    ),
    "algorithm state of other fields": (
        _set("algorithm_state", {"bogus": 1}),
        "algorithm_state cannot be restored",
    ),
    "algorithm state NaN": (
        _set("algorithm_state", {"dual_fallbacks": float("nan")}),
        "algorithm_state.* holds nan",
    ),
    "elapsed time negative": (_set("elapsed_s", -1.0), "elapsed_s must be a finite number >= 0"),
}


@pytest.mark.parametrize("change,message", TAMPERED.values(), ids=TAMPERED.keys())
def test_every_field_of_a_checkpoint_is_checked_on_resume(checkpointed, tmp_path, change, message):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    payload = load_checkpoint(checkpointed)
    change(payload)
    torch.save(payload, run_dir / "checkpoint.pt")
    before = _files(run_dir)
    with pytest.raises(ConfigError, match=message) as err:
        validate(compose_config(*LQ, "iterations=8", f"resume={run_dir}"), run_dir)
    assert str(run_dir / "checkpoint.pt") in str(err.value)  # the file is named
    assert _files(run_dir) == before


@pytest.mark.parametrize(
    "name", ["NaN gain", "covariance not positive definite", "gain of another dtype"]
)
def test_load_policy_checks_the_policy_state(checkpointed, tmp_path, name):
    change, message = TAMPERED[name]
    payload = load_checkpoint(checkpointed)
    change(payload)
    torch.save(payload, tmp_path / "checkpoint.pt")
    with pytest.raises(CheckpointError, match=message):
        load_policy(tmp_path)


def test_a_sound_checkpoint_still_resumes(checkpointed, tmp_path):
    trainer = make_trainer(
        compose_config(*LQ, "iterations=6", f"resume={checkpointed}"), tmp_path / "b"
    )
    trainer.check()
    assert trainer.policy.gain.isfinite().all()


# ---- one run per directory -------------------------------------------------------------------

HOLDER = textwrap.dedent(
    """
    import sys, time
    from pireps_torch.training.resources import hold_directory
    hold_directory(sys.argv[1])
    print("held", flush=True)
    time.sleep(600)
    """
)


def test_a_second_run_into_a_busy_directory_exits_2_and_touches_nothing(tmp_path, capsys):
    run_dir = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(run_dir)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        before = _files(run_dir)
        code, err = _callback(capsys, *LQ, f"hydra.run.dir={run_dir}")
        assert code == 2
        assert f"{run_dir.resolve()} is in use by another run (pid {holder.pid})" in err
        assert _files(run_dir) == before
        with pytest.raises(ConfigError, match="in use by another run"):
            make_trainer(compose_config(*LQ, "iterations=2"), run_dir).run()
        assert _files(run_dir) == before
    finally:
        holder.kill()  # SIGKILL: the lock goes with the process
        holder.wait()
    summary = make_trainer(compose_config(*LQ, "iterations=2"), run_dir).run()
    assert summary["status"] == "completed"  # a killed holder never leaves the directory stuck


def test_atomic_writes_use_a_temp_file_of_their_own_and_leave_none(tmp_path, monkeypatch):
    target = tmp_path / "f.json"
    names = []
    real = os.replace

    def spy(src, dst):
        names.append(Path(src).name)
        real(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    write_atomically(target, b"1")
    write_atomically(target, b"2")
    assert len(set(names)) == 2 and all(
        n.startswith("f.json.") and n.endswith(".tmp") for n in names
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]


# ---- out of resources ------------------------------------------------------------------------


def test_a_run_that_cannot_fit_in_memory_is_refused_with_the_estimate(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(
        resources, "available_bytes", lambda device: (10**9, "MemAvailable in /proc/meminfo")
    )
    run_dir = tmp_path / "run"
    code, err = _callback(capsys, *LQ, "algorithm.num_samples=10000000", f"hydra.run.dir={run_dir}")
    need = resources.iteration_bytes(
        task=make_trainer(compose_config(*LQ), tmp_path / "x").task, policy=None, num_samples=10**7
    )
    assert code == 2
    assert f"algorithm.num_samples=10000000: one iteration needs about {need / 1e9:.3g} GB" in err
    assert "1 GB is available (MemAvailable in /proc/meminfo); lower algorithm.num_samples" in err
    assert not run_dir.exists()


def test_the_memory_estimate_counts_the_rollout_tensors():
    class Task:
        state_dim, action_dim, horizon = 4, 2, 70
        noise_cov = torch.eye(2, dtype=torch.float64)

    got = resources.iteration_bytes(task=Task, policy=None, num_samples=800)
    rollout_only = 71 * 800 * (4 + 2) * 8  # states and controls alone
    assert got > rollout_only
    per_step = 4 + 3 * 2 + 2 + 2 * (4 * 7 // 2 + 1) + 2 * (4 + 1 + 2)
    assert got == int(resources.SLACK * 71 * 800 * per_step * 8)


def test_a_full_disk_keeps_the_last_good_checkpoint_and_says_so(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    real_fsync, full = os.fsync, {"after": None, "failures": 0}

    def fsync(fd):
        if full["after"] is not None and full["failures"] == 0:
            full["failures"] += 1  # the checkpoint's write fails; its temp file is removed
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    def fill_disk(iteration, metrics):
        if iteration == 4:
            full["after"] = iteration

    monkeypatch.setattr(os, "fsync", fsync)
    trainer = make_trainer(compose_config(*LQ, "iterations=9", "checkpoint_every=3"), run_dir)
    with pytest.raises(
        TrainingFailed,
        match=r"^disk full writing .*checkpoint.pt.*\(No space left on device\).*the last good checkpoint, of iteration 3, is kept",
    ):
        trainer.run(callback=fill_disk)
    assert load_checkpoint(run_dir)["iteration"] == 3
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "disk full" in metrics["error"]
    assert not list(run_dir.rglob("*.tmp"))


def test_an_unwritable_output_directory_is_refused_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = _callback(capsys, *LQ, f"hydra.run.dir={blocker / 'run'}")
    assert code == 2
    assert f"output directory {blocker / 'run'} is not writable" in err
    assert blocker.read_text() == "x"


def test_a_data_parallel_run_counts_each_process_share_on_this_machine(monkeypatch):
    class Task:
        state_dim, action_dim, horizon = 4, 2, 70
        noise_cov = torch.eye(2, dtype=torch.float64)

    class Algorithm:
        def rollouts_at(self, iteration):
            return 10**6

    share = resources.iteration_bytes(task=Task, policy=None, num_samples=250_000)
    monkeypatch.setattr(resources, "available_bytes", lambda device: (3 * share, "test"))
    cpu = torch.device("cpu")
    kwargs = {
        "task": Task,
        "policy": None,
        "algorithm": Algorithm(),
        "eval_samples": 10,
        "device": cpu,
    }
    # 4 processes on 2 machines: 2 shares here fit in 3 shares' worth of memory
    resources.check_memory(**kwargs, processes=4, processes_here=2)
    # all 4 on this machine (the default when the launcher does not say): 4 shares do not
    with pytest.raises(ConfigError, match=r"\(4 of 4 processes on this machine\)"):
        resources.check_memory(**kwargs, processes=4)
    with pytest.raises(ConfigError, match=r"algorithm.num_samples=1000000: one iteration"):
        resources.check_memory(**kwargs)


def test_a_schedule_of_n_is_checked_at_its_largest_n(monkeypatch):
    """A run whose N grows later (ScheduledPIREPS' num_samples_final) is refused at the start
    when the final N would not fit, not when it gets there."""

    class Task:
        state_dim, action_dim, horizon = 4, 2, 70
        noise_cov = torch.eye(2, dtype=torch.float64)

    start = ScheduledPIREPS(num_samples=800)
    growing = ScheduledPIREPS(num_samples=800, num_samples_final=10**6, schedule_to=100)
    fits = resources.iteration_bytes(task=Task, policy=None, num_samples=1000)
    monkeypatch.setattr(resources, "available_bytes", lambda device: (fits, "test"))
    kwargs = {"task": Task, "policy": None, "eval_samples": 10, "device": torch.device("cpu")}
    resources.check_memory(**kwargs, algorithm=start)
    with pytest.raises(ConfigError, match=r"algorithm.num_samples_final=1000000: one iteration"):
        resources.check_memory(**kwargs, algorithm=growing)
