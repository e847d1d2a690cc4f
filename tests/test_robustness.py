"""Bad input, numerical faults, kills and resumes, unsafe checkpoints, sweeps.

Runs are tiny (the linear-quadratic task, 12 steps, 48 samples), so each in-process run
takes well under a second; the few command-line tests start subprocesses only where the
process boundary is the point (SIGKILL, exit codes, a joblib multirun).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import pytest
import torch
from helpers import compose_config as _compose
from helpers import interrupt_then_resume
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.types import RunMode
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pireps_torch.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    state_from_plain,
    state_to_plain,
)
from pireps_torch.cli import ValidateConfig, make_trainer, validate
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.trainer import TrainingFailed
from pireps_torch.validation import ConfigError

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
LQ = (
    "task=linear_quadratic",
    "task.horizon=12",
    "algorithm.num_samples=48",
    "eval_samples=16",
    "eval_every=3",
    "progress=false",
)
EXPLODING = f"policy._target_={__name__.rpartition('.')[2]}.ExplodingPolicy"


class ExplodingPolicy(LinearGaussianPolicy):
    """A linear-Gaussian policy with a fault: at its ``explode_at``-th fit (0: never) its
    gains blow up by 1e30 (``fault="explode"``: finite, but the closed loop diverges) or
    become NaN (``fault="non_finite"``: the update itself leaves a non-finite policy).
    """

    def __init__(self, *, explode_at: int = 0, fault: str = "explode", **kwargs) -> None:
        super().__init__(**kwargs)
        self.explode_at, self.fault, self.fits = explode_at, fault, 0

    def fit(self, *args):
        metrics = super().fit(*args)
        self.fits += 1
        if self.fits == self.explode_at:
            if self.fault == "non_finite":
                self.gain.fill_(float("nan"))
            else:
                self.gain.mul_(1e30).add_(1e30)
        return metrics


# Tiny problems run fastest on one thread (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_math_thread")


def _env() -> dict[str, str]:
    # One math thread, as in this module (_one_math_thread): in-process and subprocess runs
    # then agree bit for bit.
    path = os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pireps_torch.cli", *args]
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, env=_env(), cwd=ROOT
    )


def _policy_state(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(run_dir)["policy_state"]


def _assert_same_policy(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def _steps(run_dir: Path, tag: str = "train/return") -> list[int]:
    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    return [e.step for e in events.Scalars(tag)]


def _without_timings(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in history]


# ---- 1. validation before anything is written ------------------------------------------------


def test_a_bad_job_stops_a_multirun_before_any_job_starts(tmp_path, capsys):
    """The validation callback composes every job of the sweep before Hydra's sweeper runs.
    (The single-run case, end to end: tests/test_cli.py.)"""
    sweep = tmp_path / "sweep"
    overrides = [f"hydra.sweep.dir={sweep}", *LQ, "seed=0,1", "algorithm.kl_bound=0.5,-1"]
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = GlobalHydra.instance().hydra.compose_config(
            "config", overrides, run_mode=RunMode.MULTIRUN
        )
        with pytest.raises(SystemExit) as info:
            ValidateConfig().on_multirun_start(config=cfg, config_name="config")
    assert info.value.code == 2
    assert capsys.readouterr().err == (
        "invalid configuration in job 1 (seed=0 algorithm.kl_bound=-1): "
        "algorithm.kl_bound must be a finite number > 0, got -1\n"
    )
    assert not sweep.exists()


def test_resume_cannot_be_swept(capsys):
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = GlobalHydra.instance().hydra.compose_config(
            "config", ["resume=/some/run", "seed=0,1"], run_mode=RunMode.MULTIRUN
        )
        with pytest.raises(SystemExit):
            ValidateConfig().on_multirun_start(config=cfg, config_name="config")
    assert "resume='/some/run' continues one run and cannot be swept" in capsys.readouterr().err


def _checkpointed_run(tmp_path: Path, *overrides: str) -> Path:
    run_dir = tmp_path / "run"
    make_trainer(_compose(*LQ, "iterations=3", *overrides), run_dir).run()
    return run_dir


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ("resume=/nonexistent/run",),
            "resume='/nonexistent/run': no such run directory or checkpoint",
        ),
        (
            ("algorithm.kl_bound=0.5",),
            "was made with other settings (algorithm.kl_bound: 0.9 -> 0.5)",
        ),
        (("seed=4",), "was made with other settings (seed: 0 -> 4)"),
        (("iterations=2",), "iterations=2 but"),
        (("resume=null",), "already holds checkpoint.pt of an earlier run"),
    ],
)
def test_a_resume_that_does_not_fit_is_refused(tmp_path, overrides, message):
    run_dir = _checkpointed_run(tmp_path)
    cfg = _compose(*LQ, "iterations=3", *overrides)
    before = load_checkpoint(run_dir)
    with pytest.raises(ConfigError) as info:
        validate(cfg, run_dir)
    assert message in str(info.value)
    assert load_checkpoint(run_dir)["iteration"] == before["iteration"]


def test_resume_of_a_run_without_checkpoint_is_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    cfg = _compose(*LQ, f"resume={tmp_path / 'empty'}")
    with pytest.raises(ConfigError, match="that run wrote no checkpoint"):
        validate(cfg, tmp_path / "empty")


# ---- 2. numerical faults -------------------------------------------------------------------


def _damage(policy: LinearGaussianPolicy, fault: str) -> None:
    if fault == "gain":  # finite, but the closed loop now diverges
        policy.gain.mul_(1e30).add_(1e30)
    else:  # an exploration covariance that is not positive definite
        policy.cov.copy_(-torch.eye(policy.action_dim).expand_as(policy.cov))


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        (
            "gain",
            "iteration 3 failed in the rollout: rollout produced NaN/Inf states first at step",
        ),
        ("covariance", "iteration 3 failed in the rollout: linalg.cholesky"),
    ],
)
def test_a_diverging_rollout_stops_the_run_and_keeps_the_last_good_checkpoint(
    tmp_path, fault, message
):
    trainer = make_trainer(_compose(*LQ, "iterations=6", "checkpoint_every=1"), tmp_path)
    good = {}

    def damage_after_iteration_2(iteration, metrics):  # called after iteration 2's checkpoint
        if iteration == 2:
            good.update({k: v.clone() for k, v in trainer.policy.state_dict().items()})
            _damage(trainer.policy, fault)

    with pytest.raises(TrainingFailed) as info:
        trainer.run(callback=damage_after_iteration_2)
    assert message in str(info.value)
    assert "the last good checkpoint, of iteration 2, is kept in" in str(info.value)
    assert (info.value.iteration, info.value.checkpoint_iteration) == (3, 2)
    kept = load_checkpoint(tmp_path)
    assert kept["iteration"] == 2
    _assert_same_policy(kept["policy_state"], good)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["status"] == "failed" and metrics["failed_iteration"] == 3
    assert metrics["checkpoint_iteration"] == 2
    assert [row["iteration"] for row in metrics["history"]] == [0, 1, 2]


def test_a_non_finite_update_never_overwrites_the_checkpoint(tmp_path):
    """The failing iteration is a checkpoint iteration: its checkpoint must not be written."""
    cfg = _compose(
        *LQ,
        "iterations=6",
        "checkpoint_every=1",
        EXPLODING,
        "+policy.explode_at=3",
        "+policy.fault=non_finite",
    )
    with pytest.raises(TrainingFailed) as info:
        make_trainer(cfg, tmp_path).run()
    assert (
        "iteration 3 failed in the update: the update left a non-finite policy (gain: 24 non-finite)"
        in str(info.value)
    )
    kept = load_checkpoint(tmp_path)
    assert kept["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in kept["policy_state"].values())


def test_rewards_that_overflow_are_caught_before_the_first_update(tmp_path):
    cfg = _compose(*LQ, "iterations=2", "task.position_cost=1e308", "task.initial_position=3.0")
    with pytest.raises(TrainingFailed) as info:
        make_trainer(cfg, tmp_path).run()
    assert "iteration 0 failed in the evaluation: the evaluation's figures are not finite" in str(
        info.value
    )
    assert "no checkpoint had been written yet" in str(info.value)
    assert not (tmp_path / "checkpoint.pt").exists()


def test_a_fault_on_the_command_line_exits_3_with_the_iteration(tmp_path):
    result = _cli(
        f"hydra.run.dir={tmp_path}",
        *LQ,
        "iterations=6",
        "eval_every=5",
        "checkpoint_every=2",
        EXPLODING,
        "+policy.explode_at=3",
    )
    assert result.returncode == 3, result.stderr
    assert (
        "training failed: iteration 4 failed in the rollout: rollout produced NaN/Inf states first at step"
    ) in result.stdout + result.stderr
    assert "the last good checkpoint, of iteration 2, is kept in" in result.stdout + result.stderr
    assert load_checkpoint(tmp_path)["iteration"] == 2


# ---- 3. checkpoint and resume ----------------------------------------------------------------


def test_resume_after_an_interruption_gives_the_uninterrupted_result(tmp_path):
    """Interrupted after iteration 5 (checkpoint at 3): resume in place redoes 4 and 5,
    and policy, algorithm state, history and TensorBoard equal the uninterrupted run's."""
    cfg = _compose(*LQ, "iterations=7", "checkpoint_every=3", "algorithm.dual_max_iterations=3")
    make_trainer(cfg, tmp_path / "reference").run()

    interrupted, summary = interrupt_then_resume(cfg, tmp_path / "run", after=5)
    assert interrupted["status"] == "interrupted" and interrupted["checkpoint_iteration"] == 3

    assert summary["status"] == "completed" and summary["resumed_from"] == [3]
    _assert_same_policy(_policy_state(tmp_path / "run"), _policy_state(tmp_path / "reference"))
    ref, run = load_checkpoint(tmp_path / "reference"), load_checkpoint(tmp_path / "run")
    assert ref["algorithm_state"] == run["algorithm_state"]  # PIREPSState.dual_fallbacks
    assert run["algorithm_state"]["dual_fallbacks"] > 0  # the state carried something
    assert torch.equal(ref["rng"]["train"], run["rng"]["train"])
    history = json.loads((tmp_path / "run" / "metrics.json").read_text())["history"]
    assert [row["iteration"] for row in history] == list(range(8))
    assert _without_timings(history) == _without_timings(ref["history"])
    assert _steps(tmp_path / "run") == list(range(1, 8))  # steps 4, 5 of the first process purged


def test_resume_into_a_new_directory_leaves_the_original(tmp_path):
    make_trainer(_compose(*LQ, "iterations=3"), tmp_path / "a").run()
    before = (tmp_path / "a" / "checkpoint.pt").read_bytes()
    cfg = _compose(*LQ, "iterations=5", f"resume={tmp_path / 'a'}")
    summary = make_trainer(cfg, tmp_path / "b").run()
    assert summary["resumed_from"] == [3]
    assert (tmp_path / "a" / "checkpoint.pt").read_bytes() == before
    assert _steps(tmp_path / "b") == [1, 2, 3, 4, 5]  # the history, replayed, then new steps


def test_a_run_killed_with_sigkill_resumes_to_the_same_final_policy(tmp_path):
    overrides = (*LQ, "iterations=30", "checkpoint_every=3", "eval_every=10")
    make_trainer(_compose(*overrides), tmp_path / "reference").run()

    run_dir = tmp_path / "killed"
    # The run to kill is told to go on far longer, so a loaded machine that lets it run on
    # before the kill lands cannot let it finish; `iterations` may change on resume.
    cmd = [
        sys.executable,
        "-m",
        "pireps_torch.cli",
        f"hydra.run.dir={run_dir}",
        *overrides,
        "iterations=100000",
    ]
    proc = subprocess.Popen(
        cmd, env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "checkpoint.pt").exists() and proc.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = load_checkpoint(run_dir)["iteration"]
    assert 3 <= killed_at < 30, f"the kill landed only at iteration {killed_at}"

    result = _cli(f"resume={run_dir}", *overrides)  # hydra.run.dir follows resume=
    assert result.returncode == 0, result.stderr
    assert f"(resumed from iteration {killed_at})" in result.stdout
    _assert_same_policy(_policy_state(run_dir), _policy_state(tmp_path / "reference"))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["resumed_from"] == [killed_at]
    assert [row["iteration"] for row in metrics["history"]] == list(range(31))
    assert _steps(run_dir) == list(range(1, 31))


class _NamedState(NamedTuple):
    count: int
    buffers: list


@dataclasses.dataclass(frozen=True)
class _Inner:
    mean: torch.Tensor
    label: str = "x"


@dataclasses.dataclass(frozen=True)
class _State:
    step: int
    inner: _Inner
    named: _NamedState
    extra: dict


class _Custom:
    def __init__(self, value=0.0):
        self.value = value

    def state_dict(self):
        return {"value": self.value}

    def load_state_dict(self, plain):
        return _Custom(plain["value"])


def test_algorithm_state_round_trips_through_plain_values(tmp_path):
    state = _State(
        step=7,
        inner=_Inner(torch.arange(3.0), "y"),
        named=_NamedState(2, [torch.ones(2), torch.zeros(1)]),
        extra={"a": [1, 2.5, None]},
    )
    plain = state_to_plain(state)
    save_checkpoint(
        tmp_path / "c.pt",
        policy=LinearGaussianPolicy(horizon=1, state_dim=1, action_dim=1),
        iteration=0,
        extra={"algorithm_state": plain},
    )
    loaded = load_checkpoint(tmp_path / "c.pt")["algorithm_state"]  # weights_only=True
    template = _State(0, _Inner(torch.zeros(3)), _NamedState(0, []), {})
    restored = state_from_plain(template, loaded)
    assert isinstance(restored, _State) and isinstance(restored.named, _NamedState)
    assert (
        restored.step == 7
        and restored.inner.label == "y"
        and restored.extra == {"a": [1, 2.5, None]}
    )
    assert torch.equal(restored.inner.mean, state.inner.mean)
    assert [b.tolist() for b in restored.named.buffers] == [[1.0, 1.0], [0.0]]
    assert state_from_plain(_Custom(), state_to_plain(_Custom(3.5))).value == 3.5


def test_a_state_a_checkpoint_cannot_hold_fails_before_anything_is_written(tmp_path):
    trainer = make_trainer(_compose(*LQ, "iterations=2"), tmp_path / "run")
    trainer.algorithm.init_state = lambda: {"solver": object()}
    with pytest.raises(CheckpointError, match=r"algorithm state\['solver'\] is of type object"):
        trainer.run()
    assert not (tmp_path / "run").exists()
    with pytest.raises(CheckpointError, match="which a safe checkpoint cannot hold"):
        save_checkpoint(
            tmp_path / "x.pt", policy=trainer.policy, iteration=0, extra={"bad": {1, 2}}
        )
    assert not (tmp_path / "x.pt").exists()


# ---- 4. safe loading ---------------------------------------------------------------------------


class _Exploit:
    """Unpickling this runs code: it creates ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_checkpoint_with_a_pickled_object_is_refused_and_runs_nothing(tmp_path):
    run_dir = _checkpointed_run(tmp_path)
    marker = tmp_path / "code_ran"
    payload = load_checkpoint(run_dir)
    payload["exploit"] = _Exploit(marker)
    torch.save(payload, run_dir / "checkpoint.pt")

    with pytest.raises(CheckpointError, match="was refused: it holds a pickled object"):
        load_checkpoint(run_dir)
    with pytest.raises(ConfigError, match=r"resume: checkpoint .* was refused"):
        validate(_compose(*LQ, "iterations=3"), run_dir)  # resume=auto finds it
    assert not marker.exists()
    torch.load(run_dir / "checkpoint.pt", weights_only=False)  # what an unsafe load would do
    assert marker.exists()


# ---- 5. sweeps ------------------------------------------------------------------------------


def _summarize_module():
    spec = importlib.util.spec_from_file_location(
        "summarize_sweep", ROOT / "tools" / "summarize_sweep.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def joblib_sweep(tmp_path_factory):
    """Two jobs in parallel with hydra-joblib-launcher; job 1 diverges at iteration 4."""
    sweep = tmp_path_factory.mktemp("sweep") / "multirun"
    result = _cli(
        "--multirun",
        "hydra/launcher=parallel",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep}",
        *LQ,
        "iterations=6",
        "eval_every=5",
        "checkpoint_every=2",
        EXPLODING,
        "+policy.explode_at=0,3",
    )
    return sweep, result


def test_a_failing_job_of_a_joblib_multirun_does_not_lose_the_other(joblib_sweep):
    sweep, result = joblib_sweep
    assert result.returncode == 1  # Hydra reports the failed job after all jobs ran
    assert "Joblib.Parallel(n_jobs=2" in result.stdout + result.stderr
    good = json.loads((sweep / "0" / "metrics.json").read_text())
    assert good["status"] == "completed" and len(good["history"]) == 7
    assert load_checkpoint(sweep / "0")["iteration"] == 6
    bad = json.loads((sweep / "1" / "metrics.json").read_text())
    assert bad["status"] == "failed" and bad["failed_iteration"] == 4
    assert load_checkpoint(sweep / "1")["iteration"] == 2


def test_each_job_records_its_hparams_for_tensorboard(joblib_sweep):
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    sweep, _ = joblib_sweep
    events = EventAccumulator(str(sweep / "1" / "tb"))
    events.Reload()
    content = events.PluginTagToContent("hparams")
    start = HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    assert start.hparams["policy.explode_at"].number_value == 3
    assert start.hparams["algorithm.kl_bound"].number_value == 0.9
    assert start.hparams["task._target_"].string_value == "pireps_torch.tasks.double_integrator"
    experiment = HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    assert "eval/return" in {m.name.tag for m in experiment.metric_infos}


def test_the_sweep_summary_marks_failed_and_broken_jobs(joblib_sweep, tmp_path, capsys):
    sweep, _ = joblib_sweep
    root = tmp_path / "sweep"
    shutil.copytree(sweep, root)
    (root / "2" / ".hydra").mkdir(parents=True)  # killed before its first metrics.json
    shutil.copy(root / "0" / ".hydra" / "config.yaml", root / "2" / ".hydra" / "config.yaml")
    (root / "3").mkdir()
    (root / "3" / "metrics.json").write_text('{"status": "compl')  # cut off mid-write
    summarize = _summarize_module()

    assert summarize.main([str(root)]) == 0
    table = capsys.readouterr().out
    lines = table.splitlines()
    assert lines[0].split("|")[1:4] == [" job ", " policy.explode_at ", " status     "]
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[1:-1]]
        for line in lines[2:6]
    }
    assert rows["0"][1:4] == ["0", "completed", "6/6"]
    assert rows["1"][1:4] == ["3", "failed", "3/6"]
    assert "iteration 4 failed in the rollout" in rows["1"][-1]
    assert rows["2"][2] == "no metrics" and rows["3"][2] == "unreadable"
    assert "4 jobs: 1 completed, 1 failed, 1 no metrics, 1 unreadable" in table
    assert summarize.main([str(root), "--strict", "--format", "json"]) == 1
    rows = json.loads(capsys.readouterr().out)
    assert [r["status"] for r in rows] == ["completed", "failed", "no metrics", "unreadable"]


def test_the_slurm_launcher_requeues_the_same_job_which_resumes():
    """hydra/launcher=slurm composes; on timeout submitit calls the launcher's checkpoint(),
    which resubmits the same job (same overrides, same directory), and resume=auto (the
    default) makes that job continue from its checkpoint."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="pip install '.[slurm]'")
    import submitit
    from hydra.utils import instantiate

    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = compose(
            config_name="config", overrides=["hydra/launcher=slurm"], return_hydra_config=True
        )
    launcher = instantiate(cfg.hydra.launcher)
    assert type(launcher).__name__ == "SlurmLauncher"
    assert launcher.params["max_num_timeout"] > 0 and launcher.params["signal_delay_s"] > 0
    args = (["seed=1"], "hydra.sweep.dir", 0, "job_id_for_0", {})
    resubmission = launcher.checkpoint(*args)
    assert isinstance(resubmission, submitit.helpers.DelayedSubmission)
    assert resubmission.function is launcher and resubmission.args == args
    assert cfg.resume == "auto"
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        parallel = compose(
            config_name="config", overrides=["hydra/launcher=parallel"], return_hydra_config=True
        )
    assert parallel.hydra.launcher._target_.endswith("JoblibLauncher")


@pytest.mark.slow
def test_a_timeout_signal_requeues_the_job_which_resumes(tmp_path, request):
    """End to end with submitit's local executor (the same signal and requeue path as SLURM):
    SIGUSR2 mid-run -> the job is requeued -> it resumes and ends with the uninterrupted policy.
    About 20 s; run with ``pytest -m slow``."""
    if "slow" not in (request.config.option.markexpr or ""):
        pytest.skip("slow: run with pytest -m slow")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="pip install '.[slurm]'")
    overrides = (*LQ, "iterations=150", "checkpoint_every=10", "eval_every=50")
    make_trainer(_compose(*overrides, "seed=0"), tmp_path / "reference").run()
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable,
        "-m",
        "pireps_torch.cli",
        "--multirun",
        "hydra/launcher=submitit_local",
        f"hydra.sweep.dir={sweep}",
        *overrides,
        "seed=0",
    ]
    proc = subprocess.Popen(
        cmd, env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    while not (sweep / "0" / "checkpoint.pt").exists():
        assert proc.poll() is None
        time.sleep(0.02)
    table = subprocess.run(["ps", "-eo", "pid,ppid,args"], capture_output=True, text=True).stdout
    rows = [line.split(None, 2) for line in table.splitlines()[1:]]
    controllers = {int(pid) for pid, ppid, _ in rows if int(ppid) == proc.pid}
    task = [
        int(pid)
        for pid, ppid, cmdline in rows
        if int(ppid) in controllers and "submitit.core._submit" in cmdline
    ]
    os.kill(task[0], signal.SIGUSR2)
    assert proc.wait(timeout=300) == 0
    metrics = json.loads((sweep / "0" / "metrics.json").read_text())
    assert metrics["status"] == "completed" and len(metrics["resumed_from"]) == 1
    _assert_same_policy(_policy_state(sweep / "0"), _policy_state(tmp_path / "reference"))
