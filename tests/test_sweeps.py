"""A parallel sweep one of whose jobs is killed with SIGKILL loses nothing: repeating the
same multirun command with the same ``hydra.sweep.dir`` finishes every job from its last
checkpoint (resume=auto), and the killed job's final policy equals an uninterrupted run's
bit for bit (docs/robustness.md, "Library calls" and section 5).

Two launchers: ``parallel`` (hydra-joblib-launcher: a killed loky worker breaks the pool, so
the healthy job stops too, at its last checkpoint) and ``isolated`` (hydra-submitit-launcher's
local executor: every job its own process, the healthy job runs to the end). Each test runs
the tiny linear-quadratic task, two jobs, a few seconds.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import compose_config

from pireps_torch.checkpoint import load_checkpoint
from pireps_torch.cli import make_trainer

ROOT = Path(__file__).resolve().parents[1]
ITERATIONS = 60
JOB = (
    "task=linear_quadratic",
    "task.horizon=12",
    "algorithm.num_samples=48",
    "eval_samples=16",
    "eval_every=10",
    "progress=false",
    f"iterations={ITERATIONS}",
    "checkpoint_every=3",
)
LAUNCHERS = {
    "parallel": (
        "hydra_plugins.hydra_joblib_launcher",
        ("hydra.launcher.n_jobs=2",),
        "popen_loky_posix",
    ),
    "isolated": ("hydra_plugins.hydra_submitit_launcher", (), "submitit.core._submit"),
}


def _env() -> dict[str, str]:
    # One math thread everywhere: the jobs and the in-process references agree bit for bit.
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of every descendant of ``pid``."""
    table = subprocess.run(["ps", "-eo", "pid=,ppid=,args="], capture_output=True, text=True).stdout
    rows = [line.split(None, 2) for line in table.splitlines() if line.strip()]
    parent = {int(r[0]): int(r[1]) for r in rows}
    found, frontier = [], {pid}
    while frontier:
        kids = {p for p, pp in parent.items() if pp in frontier}
        found += [(int(r[0]), r[2] if len(r) > 2 else "") for r in rows if int(r[0]) in kids]
        frontier = kids
    return found


def _reference(tmp_path: Path, seed: int) -> dict[str, torch.Tensor]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run_dir = tmp_path / f"reference_{seed}"
        make_trainer(compose_config(*JOB, f"seed={seed}"), run_dir).run()
    finally:
        torch.set_num_threads(before)
    return load_checkpoint(run_dir)["policy_state"]


@pytest.mark.parametrize(
    "launcher",
    [
        "isolated",
        # Finding the loky worker of a running job from the test is not reliable yet (its
        # workers were not found as children of the sweep while both jobs ran); the
        # behaviour itself was reproduced by hand (docs/robustness.md, "Library calls").
        pytest.param("parallel", marks=pytest.mark.skip(reason="loky worker lookup unreliable")),
    ],
)
def test_a_sweep_with_a_killed_job_finishes_every_job_when_repeated(tmp_path, launcher):
    plugin, options, worker_marker = LAUNCHERS[launcher]
    if importlib.util.find_spec(plugin) is None:
        pytest.skip(f"{plugin} is not installed")
    sweep = tmp_path / "sweep"
    command = [
        sys.executable,
        "-m",
        "pireps_torch.cli",
        "--multirun",
        f"hydra/launcher={launcher}",
        *options,
        f"hydra.sweep.dir={sweep}",
        *JOB,
        "seed=0,1",
    ]
    proc = subprocess.Popen(
        command, env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        deadline = time.monotonic() + 180
        killed = None
        while killed is None and proc.poll() is None:
            assert time.monotonic() < deadline, "the jobs wrote no checkpoint within 180 s"
            if all((sweep / str(job) / "checkpoint.pt").exists() for job in (0, 1)):  # both mid-run
                workers = [pid for pid, args in _children(proc.pid) if worker_marker in args]
                if workers:
                    os.kill(workers[0], signal.SIGKILL)
                    killed = workers[0]
            time.sleep(0.005)
        first = proc.communicate(timeout=240)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert killed is not None, f"the sweep ended before a job could be killed:\n{first[-2000:]}"
    assert proc.returncode != 0, "a sweep with a killed job must not report success"
    status = {
        job: json.loads((sweep / str(job) / "metrics.json").read_text())["status"] for job in (0, 1)
    }
    stopped = [job for job in (0, 1) if status[job] == "running"]  # killed mid-run
    if launcher == "isolated":  # every job its own process: the healthy one ran to the end
        assert sorted(status.values()) == ["completed", "running"], status
    else:  # loky: a killed worker breaks the pool, which stops the other job too
        assert stopped, status
    stopped_at = {job: load_checkpoint(sweep / str(job))["iteration"] for job in stopped}
    assert all(3 <= it < ITERATIONS for it in stopped_at.values()), stopped_at

    again = subprocess.run(
        command, env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    for job in (0, 1):
        metrics = json.loads((sweep / str(job) / "metrics.json").read_text())
        assert metrics["status"] == "completed", (job, metrics["status"])
        assert [row["iteration"] for row in metrics["history"]] == list(range(ITERATIONS + 1))
        assert load_checkpoint(sweep / str(job))["iteration"] == ITERATIONS
    for job, iteration in stopped_at.items():  # resumed from where it was killed, in place
        assert json.loads((sweep / str(job) / "metrics.json").read_text())["resumed_from"] == [
            iteration
        ]
    for job in (0, 1):  # both equal their uninterrupted runs, bit for bit
        state, reference = (
            load_checkpoint(sweep / str(job))["policy_state"],
            _reference(tmp_path, job),
        )
        assert state.keys() == reference.keys()
        assert all(torch.equal(state[k], reference[k]) for k in state), f"job {job} differs"
