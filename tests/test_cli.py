"""The command line: config composition, validation messages, one smoke run read back."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import compose_config as _compose
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pireps_torch.checkpoint import load_checkpoint, load_policy
from pireps_torch.cli import build
from pireps_torch.launch import (
    PORT_BASE,
    PORT_SPAN,
    SINGLE,
    LaunchEnvironment,
    launch_environment,
    process_device,
    slurm_hostnames,
    tasks_on_node,
)
from pireps_torch.validation import ConfigError

CONF = Path(__file__).resolve().parents[1] / "conf"
# The n-link, linear and obstacle tasks (the MuJoCo robots have their own config tests in
# test_mujoco.py: their state is not 2 × their controls, and task=mujoco needs a model file).
ROBOT_TASKS = {"mujoco", "acrobot", "pusher_reach", "double_link_mujoco"}
TASKS = sorted(p.stem for p in (CONF / "task").glob("*.yaml") if p.stem not in ROBOT_TASKS)
ALGORITHMS = sorted(p.stem for p in (CONF / "algorithm").glob("*.yaml"))
POLICIES = sorted(p.stem for p in (CONF / "policy").glob("*.yaml"))


@pytest.mark.parametrize("task", TASKS)
def test_every_task_config_builds(task):
    parts = build(_compose(f"task={task}"))
    assert parts["task"].state_dim == 2 * parts["task"].action_dim or task == "linear_quadratic"
    assert parts["policy"].horizon == parts["task"].horizon


# Options that need a capability the policy lacks, refused before anything runs.
_OPEN_LOOP = "open-loop PI control needs a policy without feedback"
_NO_SWITCH = r"algorithm.open_loop needs a policy with a `feedback` switch"
_ENTROPY = r"algorithm.entropy_loss_bound needs a policy with an exploration covariance"
REFUSED_PAIRS = {
    ("pi2_open_loop", "linear_gaussian"): _OPEN_LOOP,
    ("pi2_open_loop", "linear_gaussian_ilqr"): _OPEN_LOOP,
    ("pi2_open_loop", "mlp"): _NO_SWITCH,
    ("pi2_open_loop", "mixture"): _NO_SWITCH,
    ("pireps_beyond", "mixture"): _ENTROPY,
    ("pireps_entropy", "mixture"): _ENTROPY,
    ("pireps_centred", "mixture"): _ENTROPY,
}


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("policy", POLICIES)
def test_every_algorithm_and_policy_config_builds(algorithm, policy):
    refused = REFUSED_PAIRS.get((algorithm, policy))
    if refused is not None:  # the parts do not fit: refused when they are put together
        with pytest.raises(ConfigError, match=refused):
            build(_compose(f"algorithm={algorithm}", f"policy={policy}"))
        return
    parts = build(_compose(f"algorithm={algorithm}", f"policy={policy}"))
    # N real rollouts per iteration: the paper's 800; model-based PI-REPS collects 5 (its
    # 1000 virtual ones per update come from the models)
    assert parts["algorithm"].num_samples == (5 if algorithm == "pireps_model_based" else 800)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("algorithm.kl_bound=0", "algorithm.kl_bound must be a finite number > 0, got 0"),
        ("algorithm.kl_bound=-1", "algorithm.kl_bound must be a finite number > 0, got -1"),
        ("algorithm.num_samples=1", "algorithm.num_samples must be an integer >= 2, got 1"),
        ("task.dt=0", "task.dt must be a finite number > 0, got 0"),
        ("task.dt=-0.1", "task.dt must be a finite number > 0, got -0.1"),
        ("task.noise_std=0", "task.noise_std must be a finite number > 0"),
        ("task.torque_limit=-5", "task.torque_limit must be a finite number > 0"),
        ("algorithm.weighting=trajectory", "algorithm.weighting must be one of 'step', 'episode'"),
        ("iterations=0", "iterations must be an integer >= 1, got 0"),
        ("dtype=float16", "dtype must be one of"),
        ("policy.init_std=0", "policy.init_std must be a finite number > 0"),
        ("iterations=1.5", "iterations must be an integer >= 1, got 1.5"),
        ("task.horizon=abc", "task.horizon must be an integer >= 1, got 'abc'"),
        ("task.num_links=2.5", "task.num_links must be an integer >= 1, got 2.5"),
        ("task.reward_steps=100", "task.reward_steps must be <= horizon + 1 = 71, got 100"),
        ("progress=maybe", "progress must be true or false, got 'maybe'"),
        ("shards=0", "shards must be null or an integer >= 1, got 0"),
        ("average_from=0", "average_from must be an integer >= 1, got 0"),
        ("average_from=151", "average_from=151 is past iterations=150"),
        ("resume=true", "resume must be null, 'auto' or a run directory, got True"),
        ("device=tpu", "device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got 'tpu'"),
        ("device=cuda:x", "device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got 'cuda:x'"),
        ("task.device=meta", "task.device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got 'meta'"),
        ("task.dtype=int8", "task.dtype must be one of ['float32', 'float64'], got 'int8'"),
        (
            "+algorithm.klbound=0.5",
            "algorithm.klbound is not a setting of pireps_torch.algorithms.ScheduledPIREPS; allowed: "
            "num_samples_final, kl_bound_final,",
        ),
        (
            "policy._target_=pireps_torch.policies.Nope",
            "policy._target_='pireps_torch.policies.Nope' cannot be imported",
        ),
        (
            "+policy.horizon=50",
            "policy.horizon=50 does not fit the task, whose horizon is 70; leave policy.horizon unset",
        ),
        (
            "+policy.state_dim=3",
            "policy.state_dim=3 does not fit the task, whose state_dim is 4",
        ),
        (
            "policy.dtype=float32",
            "the policy is torch.float32 on cpu but the task is torch.float64 on cpu; "
            "policy.dtype/policy.device must match task.dtype/task.device",
        ),
    ],
)
def test_bad_values_are_named(override, message):
    with pytest.raises(ConfigError) as info:
        build(_compose(override))
    assert message in str(info.value)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_a_device_this_machine_lacks_is_refused():
    with pytest.raises(ConfigError, match="device='cuda' but no CUDA device is available here"):
        build(_compose("device=cuda"))
    with pytest.raises(
        ConfigError, match=r"policy\.device='cuda:1' but no CUDA device is available"
    ):
        build(_compose("policy.device=cuda:1"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_cuda_index_past_the_last_device_is_refused():
    count = torch.cuda.device_count()
    with pytest.raises(
        ConfigError, match=f"device='cuda:{count}' but this machine has {count} CUDA device"
    ):
        build(_compose(f"device=cuda:{count}"))


def _run(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pireps_torch.cli", f"hydra.run.dir={tmp_path}", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def test_bad_value_stops_the_run_with_exit_code_2_writing_nothing(tmp_path):
    """Validated before Hydra creates anything: the run directory gets no .hydra/, no log,
    and what was in it before stays."""
    run_dir = tmp_path / "existing"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("mine")
    result = _run(run_dir, "algorithm.kl_bound=-1")
    assert result.returncode == 2
    assert (
        "invalid configuration: algorithm.kl_bound must be a finite number > 0, got -1"
        in result.stderr
    )
    assert sorted(p.name for p in run_dir.iterdir()) == ["notes.txt"]
    assert (run_dir / "notes.txt").read_text() == "mine"


def test_unknown_task_is_refused_with_the_options(tmp_path):
    result = _run(tmp_path, "task=pendubot")
    assert result.returncode != 0
    assert "Could not find 'task/pendubot'" in result.stderr
    assert "double_link" in result.stderr  # Hydra lists the available options


def test_smoke_run_writes_tensorboard_metrics_and_checkpoint(tmp_path):
    result = _run(
        tmp_path,
        "iterations=3",
        "eval_every=2",
        "eval_samples=64",
        "algorithm.num_samples=64",
        "task.horizon=20",
        "task.reward_steps=5",
        "progress=false",
        "seed=3",
    )
    assert result.returncode == 0, result.stderr
    assert f"tensorboard --logdir {tmp_path / 'tb'}" in result.stdout

    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert "eval/swing_up" in events.Tags()["images"]  # the final policy drawn as in Fig. 2
    expected = {
        "train/return",
        "train/pi_objective",
        "eval/return",
        "eval/pi_objective",
        "eval/balance_error",
        "eval/success_rate",
        "dual/kl_mean",
        "dual/eta_mean",
        "dual/ess_mean",
        "dual/fallbacks",
        "time/rollout",
        "time/dual",
        "time/fit",
        "policy/exploration_std",
    }
    assert expected <= tags
    assert [e.step for e in events.Scalars("train/return")] == [1, 2, 3]
    assert [e.step for e in events.Scalars("eval/balance_error")] == [0, 2, 3]
    kl = [e.value for e in events.Scalars("dual/kl_mean")]
    assert all(abs(v - 0.9) < 1e-3 for v in kl)

    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["status"] == "completed"
    assert metrics["config"]["algorithm"]["kl_bound"] == 0.9
    assert len(metrics["history"]) == 4  # iteration 0 (evaluation) and 1–3
    assert metrics["final"]["eval/success_rate"] == pytest.approx(
        [e.value for e in events.Scalars("eval/success_rate")][-1]
    )
    checkpoint = load_checkpoint(tmp_path / "checkpoint.pt")
    assert checkpoint["iteration"] == 3
    assert load_policy(tmp_path).horizon == 20


# ---- data-parallel launches (pireps_torch.launch): the environment torchrun or SLURM sets --


def test_slurm_node_lists_and_tasks_per_node_are_expanded():
    assert slurm_hostnames("gpu[01-03,7],cpu1") == ["gpu01", "gpu02", "gpu03", "gpu7", "cpu1"]
    assert slurm_hostnames("n[1-2]-ib[0-1]") == ["n1-ib0", "n1-ib1", "n2-ib0", "n2-ib1"]
    assert slurm_hostnames("solo") == ["solo"]
    assert [tasks_on_node("2(x3),1", node) for node in range(4)] == [2, 2, 2, 1]
    with pytest.raises(ConfigError, match=r"node 4 is not in the SLURM tasks per node '2\(x3\),1'"):
        tasks_on_node("2(x3),1", 4)


def test_a_slurm_task_maps_to_its_rank_world_and_rendezvous():
    """Task 5 of an srun step of 2 nodes × 4 tasks: rank 5, local rank 1 on the second node."""
    environ = {
        "SLURM_JOB_ID": "123456",
        "SLURM_PROCID": "5",
        "SLURM_LOCALID": "1",
        "SLURM_NODEID": "1",
        "SLURM_NTASKS": "8",
        "SLURM_STEP_NUM_TASKS": "8",
        "SLURM_STEP_TASKS_PER_NODE": "4(x2)",
        "SLURM_STEP_NODELIST": "node[07-08]",
        "SLURM_JOB_NODELIST": "node[07-08]",
    }
    env = launch_environment(environ)
    assert env == LaunchEnvironment(
        rank=5,
        world_size=8,
        local_rank=1,
        local_world_size=4,
        master_addr="node07",
        master_port=PORT_BASE + 123456 % PORT_SPAN,
        source="slurm",
    )
    assert env.distributed
    assert launch_environment({**environ, "MASTER_PORT": "29400"}).master_port == 29400
    # a batch script (no srun step) is one process, whatever its allocation
    batch = {k: v for k, v in environ.items() if not k.startswith("SLURM_STEP")}
    assert launch_environment(batch) == SINGLE
    # torchrun inside an allocation: torchrun's variables win
    torchrun = {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"}
    env = launch_environment({**environ, **torchrun, "MASTER_ADDR": "h", "MASTER_PORT": "1"})
    assert (env.rank, env.world_size, env.local_rank, env.local_world_size) == (3, 4, 1, 2)
    assert (env.master_addr, env.master_port, env.source) == ("h", 1, "torchrun")
    assert launch_environment({}) == SINGLE
    with pytest.raises(ConfigError, match="SLURM_PROCID must be an integer, got 'x'"):
        launch_environment({**environ, "SLURM_PROCID": "x"})


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_more_processes_than_gpus_is_refused():
    env = LaunchEnvironment(rank=0, world_size=2, local_world_size=2, source="torchrun")
    with pytest.raises(
        ConfigError,
        match=r"device='cuda' with 2 processes on this machine, but it has 0 visible CUDA",
    ):
        process_device(env, "cuda")
    assert process_device(env, "cpu") == "cpu"


def test_the_slurm_launcher_config_composes_with_a_multi_node_run():
    cfg = _compose(
        "hydra/launcher=slurm",
        "hydra.launcher.nodes=2",
        "hydra.launcher.tasks_per_node=4",
        "hydra.launcher.gpus_per_node=4",
        hydra=True,
    )
    launcher = cfg.hydra.launcher
    assert (
        launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    )
    assert (launcher.nodes, launcher.tasks_per_node, launcher.gpus_per_node) == (2, 4, 4)
    assert launcher.cpus_per_task == 4 and launcher.partition is None
    assert launcher.setup == ["export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK"]


def test_only_process_zero_writes_hydra_files(monkeypatch):
    """hydra.output_subdir is .hydra for a single process and process 0, None for the rest."""
    for environ, expected in [({}, ".hydra"), ({"RANK": "0"}, ".hydra"), ({"RANK": "1"}, None)]:
        for key in ("RANK", "WORLD_SIZE", "SLURM_STEP_NUM_TASKS", "SLURM_PROCID"):
            monkeypatch.delenv(key, raising=False)
        if environ:
            monkeypatch.setenv("WORLD_SIZE", "2")
        for key, value in environ.items():
            monkeypatch.setenv(key, value)
        assert _compose(hydra=True).hydra.output_subdir == expected
