"""The thread policy: the decision from faked CPUs, quotas, launchers and environments, the
override, the messages; the config key and its exit code."""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from helpers import compose_config

from pireps_torch import threads
from pireps_torch.cli import build
from pireps_torch.threads import (
    MAX_HELPERS,
    SAMPLES_PER_THREAD,
    algorithm_samples,
    apply_threads,
    cgroup_cpus,
    check_threads,
    choose_threads,
    config_samples,
    helper_threads,
    set_helper_threads,
    split_batch,
)
from pireps_torch.validation import ConfigError


@pytest.fixture
def machine(monkeypatch):
    """A fake machine: ``machine(cpus=…, affinity=…, quota=…, load=…)`` sets what the readers
    report (a quiet 16-CPU machine by default)."""

    def fake(*, cpus=16, affinity=None, quota=None, load=0.0, cores=None):
        monkeypatch.setattr(threads, "machine_cpus", lambda: cpus)
        monkeypatch.setattr(threads, "torch_default_threads", lambda: cores or cpus)
        monkeypatch.setattr(
            threads, "affinity_cpus", lambda: cpus if affinity is None else affinity
        )
        monkeypatch.setattr(threads, "cgroup_cpus", lambda: quota)
        monkeypatch.setattr(threads, "load_average", lambda: load)

    fake()
    return fake


@pytest.fixture
def torch_threads():
    """Restore torch's intra-op threads, and no helper threads, after a test that applies a
    choice."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)
    set_helper_threads(0)


BIG = 1000 * SAMPLES_PER_THREAD  # a batch that would pay for any number of threads


def test_small_batches_get_one_thread_however_many_cpus(machine):
    choice = choose_threads(num_samples=800, environ={})
    assert choice.threads == 1
    assert choice.limited_by == ("N = 800",)
    assert choice.limits["CPU affinity"] == 16
    # one more thread per SAMPLES_PER_THREAD samples
    assert choose_threads(num_samples=2 * SAMPLES_PER_THREAD, environ={}).threads == 2
    assert choose_threads(num_samples=5 * SAMPLES_PER_THREAD + 1, environ={}).threads == 5


def test_a_large_batch_on_a_quiet_machine_uses_every_cpu(machine):
    choice = choose_threads(num_samples=BIG, environ={})
    assert choice.threads == 16
    assert choice.interop == 16
    assert choice.limited_by == ("CPU affinity", "torch's default", "load 0.00 on 16 CPUs")
    assert choose_threads(environ={}).threads == 16  # no size given: the size does not limit


def test_affinity_the_cgroup_quota_and_the_physical_cores_cap_the_threads(machine):
    machine(cpus=64, affinity=6)
    assert choose_threads(num_samples=BIG, environ={}).threads == 6
    machine(cpus=32, cores=16)  # torch's default, one per physical core: no hyperthreads
    choice = choose_threads(num_samples=BIG, environ={})
    assert (choice.threads, choice.limited_by) == (16, ("torch's default",))
    machine(cpus=64, affinity=6, quota=2.5)  # a fractional quota rounds down
    choice = choose_threads(num_samples=BIG, environ={})
    assert choice.threads == 2
    assert choice.limited_by == ("cgroup quota 2.5 CPUs",)
    machine(cpus=64, quota=0.5)  # less than a CPU still runs one thread
    assert choose_threads(num_samples=BIG, environ={}).threads == 1


def test_the_environment_caps_the_threads(machine):
    choice = choose_threads(num_samples=BIG, environ={"OMP_NUM_THREADS": "3"})
    assert (choice.threads, choice.limited_by) == (3, ("OMP_NUM_THREADS=3",))
    choice = choose_threads(num_samples=BIG, environ={"SLURM_CPUS_PER_TASK": "4"})
    assert (choice.threads, choice.limited_by) == (4, ("SLURM_CPUS_PER_TASK=4",))
    # values that are not positive integers are not limits
    assert choose_threads(num_samples=BIG, environ={"OMP_NUM_THREADS": "x"}).threads == 16
    assert choose_threads(num_samples=BIG, environ={"OMP_NUM_THREADS": "0"}).threads == 16


def test_torchrun_processes_share_the_cpus_and_the_batch(machine):
    environ = {"LOCAL_WORLD_SIZE": "4", "WORLD_SIZE": "4"}
    choice = choose_threads(num_samples=BIG, environ=environ)
    assert (choice.threads, choice.limited_by) == (4, ("torchrun LOCAL_WORLD_SIZE=4",))
    # N = 4 · 3 · SAMPLES_PER_THREAD: each of the 4 processes rolls out a quarter, 3 threads' worth
    choice = choose_threads(num_samples=12 * SAMPLES_PER_THREAD, environ=environ)
    assert choice.threads == 3
    assert choice.limited_by == (f"N = {3 * SAMPLES_PER_THREAD} per process",)
    # more processes than CPUs: one thread each
    assert choose_threads(num_samples=BIG, environ={"LOCAL_WORLD_SIZE": "32"}).threads == 1


@pytest.mark.parametrize(
    ("n_jobs", "expected"), [(4, 4), (16, 1), (3, 5), (-1, 1), (-5, 1), (-9, 2), (-17, 16)]
)
def test_joblib_sweeps_give_each_job_its_share(machine, n_jobs, expected):
    launcher = {
        "_target_": "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher",
        "n_jobs": n_jobs,
    }
    choice = choose_threads(num_samples=BIG, launcher=launcher, environ={})
    assert choice.threads == expected  # -k: all CPUs but k - 1 run jobs, as joblib counts
    if expected < 16:
        assert choice.limited_by == (f"joblib n_jobs={n_jobs}",)


def test_submitit_jobs_use_their_cpus_per_task_and_other_launchers_nothing(machine):
    launcher = {"_target_": "hydra_plugins.hydra_submitit_launcher.X", "cpus_per_task": 2}
    assert choose_threads(num_samples=BIG, launcher=launcher, environ={}).threads == 2
    basic = {"_target_": "hydra._internal.core_plugins.basic_launcher.BasicLauncher"}
    assert choose_threads(num_samples=BIG, launcher=basic, environ={}).threads == 16


def test_a_loaded_machine_gets_the_cores_its_load_leaves(machine):
    machine(cpus=8, load=5.2)
    choice = choose_threads(num_samples=BIG, environ={})
    assert (choice.threads, choice.limited_by) == (3, ("load 5.20 on 8 CPUs",))
    machine(cpus=2, load=6.0)  # three times as many busy processes as cores: still one
    assert choose_threads(num_samples=BIG, environ={}).threads == 1
    machine(cpus=8, load=None)  # no load average: no limit from it
    assert choose_threads(num_samples=BIG, environ={}).threads == 8


def test_an_integer_overrides_every_source(machine):
    machine(cpus=2, load=9.0)
    choice = choose_threads(4, num_samples=800, environ={"OMP_NUM_THREADS": "1"})
    assert (choice.threads, choice.interop, choice.requested) == (4, 4, 4)
    assert choice.limited_by == ("threads setting",)
    assert "threads=4 set; more than the 2 CPUs this process may use" in choice.describe()
    assert choose_threads(None, num_samples=800, environ={}).threads == 1  # None is auto


@pytest.mark.parametrize("value", [0, -2, 1.5, "two", "", True, [2]])
def test_bad_settings_are_refused_by_name(value):
    with pytest.raises(ConfigError) as info:
        check_threads(value)
    assert str(info.value) == f"threads must be 'auto' or an integer >= 1, got {value!r}"
    with pytest.raises(ConfigError, match="threads must be 'auto' or an integer >= 1"):
        choose_threads(value)


def test_the_config_key_is_checked_with_the_others():
    assert compose_config().threads == "auto"
    build(compose_config("threads=3"))
    with pytest.raises(ConfigError, match=r"threads must be 'auto' or an integer >= 1, got 0$"):
        build(compose_config("threads=0"))


def test_a_bad_setting_stops_the_command_with_exit_code_2(tmp_path):
    cmd = [sys.executable, "-m", "pireps_torch.cli", f"hydra.run.dir={tmp_path}", "threads=many"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 2
    assert (
        "invalid configuration: threads must be 'auto' or an integer >= 1, got 'many'"
        in result.stderr
    )
    assert list(tmp_path.iterdir()) == []


def test_config_samples_is_the_largest_batch_of_rollouts():
    assert config_samples(compose_config()) == 800
    assert config_samples(compose_config("algorithm.num_samples=5000")) == 5000
    # model-based PI-REPS: 5 real rollouts, 1000 virtual ones per update
    assert config_samples(compose_config("algorithm=pireps_model_based")) == 1000
    assert config_samples({"algorithm": {"_target_": "x"}}) is None
    # the same from the built objects (pt.train)
    assert algorithm_samples(build(compose_config())["algorithm"]) == 800
    model_based = build(compose_config("algorithm=pireps_model_based"))["algorithm"]
    assert algorithm_samples(model_based) == 1000
    assert algorithm_samples(object()) is None


def test_apply_sets_torch_and_logs_each_decision_once(machine, torch_threads, caplog):
    machine(cpus=4)
    with caplog.at_level(logging.INFO, logger="pireps_torch.threads"):
        first = apply_threads(num_samples=800, environ={})
        apply_threads(num_samples=800, environ={})
        assert torch.get_num_threads() == first.threads == 1
        apply_threads(3, environ={})
        assert torch.get_num_threads() == 3
    lines = [r.getMessage() for r in caplog.records if r.name == "pireps_torch.threads"]
    assert len(lines) == 2
    assert lines[0].startswith("math threads: 1 intra-op")
    assert "limited by N = 800 → 1; also CPU affinity → 4" in lines[0]
    assert "(threads=3 set)" in lines[1]


def test_one_thread_runs_get_helpers_from_the_cpus_they_were_given(machine):
    """Helpers (for the dual's Gram products) where auto chooses one intra-op thread: as many
    as the CPUs given allow beside it, up to MAX_HELPERS; the load does not limit them."""
    assert choose_threads(num_samples=800, environ={}).helpers == MAX_HELPERS
    machine(cpus=2)
    choice = choose_threads(num_samples=800, environ={})
    assert (choice.threads, choice.helpers) == (1, 1)
    assert choice.describe().startswith(
        "math threads: 1 intra-op, 1 inter-op, 1 helper for the dual's Gram products"
    )
    machine(cpus=2, load=6.0)  # a busy machine: one intra-op thread, the helper all the same
    assert choose_threads(num_samples=BIG, environ={}).helpers == 1
    machine(cpus=1)
    assert choose_threads(num_samples=800, environ={}).helpers == 0
    machine(cpus=16)
    assert choose_threads(num_samples=BIG, environ={}).helpers == 0  # 16 intra-op threads
    for environ in ({"LOCAL_WORLD_SIZE": "16"}, {"OMP_NUM_THREADS": "1"}):
        assert choose_threads(num_samples=800, environ=environ).helpers == 0  # one CPU given
    assert choose_threads(num_samples=800, environ={"OMP_NUM_THREADS": "2"}).helpers == 1
    joblib = {"_target_": "hydra_plugins.hydra_joblib_launcher.X", "n_jobs": 8}  # 2 CPUs a job
    assert choose_threads(num_samples=800, launcher=joblib, environ={}).helpers == 1
    assert choose_threads(1, num_samples=800, environ={}).helpers == 0  # an override: none


def test_apply_sets_the_helper_threads(machine, torch_threads):
    machine(cpus=3)
    apply_threads(num_samples=800, environ={})
    assert helper_threads() == 2
    apply_threads(1, environ={})
    assert helper_threads() == 0


def test_split_batch_gives_every_row_once_and_waits_for_every_share(monkeypatch):
    monkeypatch.setattr(threads, "MIN_SPLIT_VALUES", 100)
    seen: list[tuple[int, int, int, bool, bool]] = []

    def record(rows: slice, share: int) -> None:
        mode = (torch.is_grad_enabled(), torch.is_inference_mode_enabled())
        seen.append((rows.start, rows.stop, share, *mode))

    try:
        set_helper_threads(2)
        with torch.inference_mode():
            split_batch(record, 10, values=100)
        assert sorted(seen) == [
            (0, 3, 0, False, True),
            (3, 6, 1, False, True),
            (6, 10, 2, False, True),
        ]
        seen.clear()
        split_batch(record, 10, values=100, max_shares=2)  # e.g. two scratch buffers
        assert sorted(seen) == [(0, 5, 0, True, False), (5, 10, 1, True, False)]
        seen.clear()
        split_batch(record, 5, values=100, min_rows=2)  # two shares of at least two rows
        assert sorted(seen) == [(0, 2, 0, True, False), (2, 5, 1, True, False)]
        seen.clear()
        split_batch(record, 10, values=99)  # too little work to hand out
        split_batch(record, 1, values=10**6)  # one row
        assert seen == [(0, 10, 0, True, False), (0, 1, 0, True, False)]

        def fail_late(rows: slice, share: int) -> None:
            if share > 0:
                raise ValueError(f"share {share}")
            seen.append((rows.start, rows.stop, share, True, True))

        seen.clear()
        with pytest.raises(ValueError, match="share"):
            split_batch(fail_late, 10, values=100)
        assert seen == [(0, 3, 0, True, True)]

        # the caller's error is raised once every started share has finished
        set_helper_threads(1)
        started, finished = threading.Event(), threading.Event()

        def fail_first(rows: slice, share: int) -> None:
            if share == 0:
                assert started.wait(10)  # the helper is inside its share
                raise RuntimeError("the caller's share")
            started.set()
            time.sleep(0.2)
            finished.set()

        with pytest.raises(RuntimeError, match="the caller's share"):
            split_batch(fail_first, 10, values=100)
        assert finished.is_set()

        # a share that no helper has started when the caller is done is done by the caller
        release = threading.Event()
        threads._pool().submit(release.wait)  # the only helper is busy
        ran_on: list[tuple[int, str]] = []
        try:
            split_batch(
                lambda rows, share: ran_on.append((share, threading.current_thread().name)),
                10,
                values=100,
            )
        finally:
            release.set()
        caller = threading.current_thread().name
        assert ran_on == [(0, caller), (1, caller)]
    finally:
        set_helper_threads(0)
    assert helper_threads() == 0
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="helper threads must be an integer >= 0"):
            set_helper_threads(bad)


def test_threads_that_start_the_helpers_at_once_share_one_pool(monkeypatch):
    """User threads that solve duals at the same time start one pool between them, and a
    split that finds the helpers set to 0 under it runs every share on its caller."""
    set_helper_threads(2)
    try:
        start, pools = threading.Barrier(8), []

        def first_use() -> None:
            start.wait(10)
            pools.append(threads._pool())

        users = [threading.Thread(target=first_use) for _ in range(8)]
        for user in users:
            user.start()
        for user in users:
            user.join(10)
        assert len(pools) == 8 and all(pool is pools[0] for pool in pools)
        assert pools[0] is not None
    finally:
        set_helper_threads(0)
    assert threads._pool() is None
    # `shares` counted with 2 helpers, the pool gone by the time the split asks for it
    monkeypatch.setattr(threads, "MIN_SPLIT_VALUES", 1)
    monkeypatch.setitem(threads._helpers, "count", 2)
    monkeypatch.setattr(threads, "_pool", lambda: None)
    ran_on: list[tuple[int, str]] = []
    split_batch(lambda rows, share: ran_on.append((share, threading.current_thread().name)), 9, 9)
    caller = threading.current_thread().name
    assert sorted(ran_on) == [(0, caller), (1, caller), (2, caller)]


def _cgroup(tmp_path: Path, proc: str, files: dict[str, str]) -> float | None:
    for name, text in files.items():
        path = tmp_path / "fs" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "cgroup").write_text(proc)
    return cgroup_cpus(tmp_path / "fs", tmp_path / "cgroup")


def test_cgroup_v2_quota_is_read_from_the_process_cgroup_and_its_parents(tmp_path):
    proc = "0::/jobs/job1\n"
    assert _cgroup(tmp_path, proc, {"jobs/job1/cpu.max": "150000 100000\n"}) == 1.5
    assert _cgroup(tmp_path, proc, {"jobs/job1/cpu.max": "max 100000\n"}) is None
    # the parent's quota is tighter: it holds
    assert _cgroup(tmp_path, proc, {"jobs/cpu.max": "100000 100000\n"}) == 1.0
    # inside a container the path names the host's cgroup; the namespace root holds the file
    assert _cgroup(tmp_path / "c", "0::/docker/abc\n", {"cpu.max": "400000 100000"}) == 4.0


def test_cgroup_v1_quota_and_no_quota(tmp_path):
    proc = "4:cpu,cpuacct:/slurm/job7\n1:memory:/x\n"
    quota = {
        "cpu,cpuacct/slurm/job7/cpu.cfs_quota_us": "200000\n",
        "cpu,cpuacct/slurm/job7/cpu.cfs_period_us": "100000\n",
    }
    assert _cgroup(tmp_path, proc, quota) == 2.0
    unlimited = {"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}
    assert _cgroup(tmp_path / "u", "1:cpu:/\n", unlimited) is None
    assert _cgroup(tmp_path / "none", "", {}) is None  # nothing readable: no quota


def test_a_run_resumes_with_another_thread_setting():
    """The setting is not part of a run's identity, nor is its absence in older checkpoints."""
    from pireps_torch.training.persistence import config_differences

    assert config_differences({"threads": "auto", "seed": 0}, {"threads": 2, "seed": 0}) == []
    assert config_differences({"seed": 0}, {"threads": "auto", "seed": 0}) == []


def test_the_run_summary_records_the_threads_it_computed_with(tmp_path, torch_threads):
    # Results are bit-for-bit reproducible at one thread count only: metrics.json says which.
    import json

    import pireps_torch as pt
    from pireps_torch.tasks.linear_quadratic import double_integrator

    task = double_integrator()
    policy = pt.LinearGaussianPolicy.for_task(task)
    algorithm = pt.PIREPS(num_samples=32)
    summary = pt.train(
        task, policy, algorithm, iterations=1, eval_samples=16, output_dir=tmp_path, threads=1
    )
    assert summary["math_threads"] == 1 == torch.get_num_threads()
    assert summary["helper_threads"] == 0  # an integer setting: no helpers
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert (written["math_threads"], written["helper_threads"]) == (1, 0)


def test_the_run_summary_records_the_helper_threads(tmp_path, machine, torch_threads):
    import pireps_torch as pt
    from pireps_torch.tasks.linear_quadratic import double_integrator

    machine(cpus=2)
    task = double_integrator()
    policy = pt.LinearGaussianPolicy.for_task(task)
    summary = pt.train(
        task,
        policy,
        pt.PIREPS(num_samples=32),
        iterations=1,
        eval_samples=16,
        output_dir=tmp_path,
        threads="auto",
    )
    assert (summary["math_threads"], summary["helper_threads"]) == (1, 1)
