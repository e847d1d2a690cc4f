"""Benchmark suite: rollouts beside MuJoCo, the dual beside scipy and LBFGS, iterations, scaling.

    python tools/bench.py                       # everything, CPU, about 10 minutes on 2 cores
    python tools/bench.py --quick               # N = 800 only, no LBFGS / training / 1e5 rows
    python tools/bench.py --sections rollout,dual --device cuda
    python tools/bench.py --cold-compile        # a fresh inductor cache: first-ever compile cost

Sections (each prints a Markdown table; docs/performance.md collects them):

- ``rollout``: control steps per second of a full `rollout` (policy, noise, densities, rewards)
  for the double and quad link at the default integrator (semi-implicit Euler, 10 substeps),
  T = 70, N = 800 and 80 000, float32 and float64, eager and ``torch.compile``d, beside
  ``mujoco.rollout`` (2 threads) of the same discrete map (tools/mujoco_reference.py) under
  the same controls, with the largest state difference of the two trajectories. Compile
  seconds are the first call's extra time, reported beside the steady-state figures.
- ``dual``: all T = 70 step duals of one double-link iteration at N = 800 (14 features): ours
  (batched Newton), ``torch.optim.LBFGS`` per step (ours, ``solver="lbfgs"``), and scipy's
  L-BFGS-B per step on the plain (θ, η) dual with an analytic gradient, as the numpy REPS
  codes do; worst |KL − ε| and worst feature error of each.
- ``iteration``: seconds per phase of one step-based PI-REPS iteration, double link, N = 800.
- ``train``: wall and CPU time of the default ``pireps-train`` run (100 iterations,
  evaluations, logging, checkpoints) in a fresh process per run, at each of
  ``--train-threads`` (OMP_NUM_THREADS), eager and with ``task.compile=true`` (compile time
  included; ``--cold-compile`` empties inductor's cache first). ``--baseline PATH`` runs the
  same job from another checkout of the repository beside this one, alternating the two,
  and prints the ratio and both final evaluations.
- ``sampler``: float64 standard normals, ``torch.randn`` beside a vectorised Box–Muller
  transform over ``torch.rand`` (what ``gaussian.standard_normal`` was), at the default
  run's (70, 800, 2) and at (70, 80 000, 2), at 1 and 2 threads, each in a fresh process
  beside ``--sampler-load`` busy processes (0 and one per core by default).
- ``rbd``: the torch-native rigid-body dynamics (`RigidBodyDynamics`) of gymnasium's 7-DoF
  Pusher arm beside MuJoCo on the same model at N = 800 and 80 000: forward dynamics against
  ``mj_forward`` in a loop, one control step (10 substeps) against ``mujoco.rollout``, eager
  and ``torch.compile``d, with the ratios and the largest relative difference from MuJoCo.
- ``scaling``: iteration time and peak memory against N (1e2 … 1e5, double link) and against
  the number of links (2, 4, 7; N = 800), each point the median of ``--scaling-processes``
  fresh processes (default 3) that all time the same (second) iteration, with the fastest
  process beside it: on a shared machine the spread between processes is larger than the
  effect being measured. The processes run in rounds, every point once per round, so a
  drift in the machine's speed does not favour one N; the growth of the time per sample
  from one N to the next is printed under the table.

- ``mujoco``: closed-loop batched MuJoCo rollouts (`pireps_torch.dynamics.mujoco`, one
  ``mujoco.rollout`` call per control step with the feedback in between) at N = 800 against
  one open-loop ``mujoco.rollout`` call of the same controls (the upper bound) and a naive
  Python ``mj_step`` loop, as ratios from one run: the double link as MJCF, gymnasium's
  pusher arm and dm_control's acrobot where those packages are installed.
- ``machine``: how to use a machine. The default job shortened to ``--machine-iterations``
  (default 10), as whole ``pireps-train`` processes: alone, two at once, and beside three times
  as many busy processes as cores, with torch's default threads and with ``threads=auto``;
  then one iteration at each ``--machine-samples`` N as one run with a thread per core against
  as many one-thread runs at once. Sized for about 5 minutes on a quiet 2-core machine.
- ``crossover``: one iteration at each ``--crossover-samples`` N with 1 thread and with every
  usable CPU, each alone in a fresh process: where a second thread starts to pay.
- ``helpers``: on one intra-op thread, the dual's Gram products without and with the helper
  threads that ``threads=auto`` adds (`pireps_torch.threads.split_batch`; as many as the
  usable CPUs allow, at most 3): `moments` on the default run's (B, 16, 800) shape for B
  from 8 to 70 (the Newton loop's batch shrinks as problems finish), then `solve_dual` of
  one double-link iteration at each ``--helpers-samples`` N, whether its weights are the
  same bits. The two forms alternate in ``--repeats`` × 3 rounds; medians.

- ``distributed``: one step-based PI-REPS iteration, double link, N = 80 000
  (``--distributed-samples``), as P = 2 one-thread processes (a gloo group, the N samples in
  2 shards, one each) against one process with 2 threads and one with 1 thread drawing the
  same 2 shards: seconds per phase (the slowest process), the speed-up over 2 threads, the
  parallel efficiency against 1 thread (t₁ / (P · t_P)), the dual's identities at P = 2, the
  largest relative difference of the updated policies, the most P = 2 could gain over
  2 threads at 100% efficiency (2 · t_2thr / t₁), and the all-reduces of one iteration
  (calls, bytes, per Newton iteration of the dual). Each configuration runs in fresh
  processes, each timing its second iteration (the first, of the same size, warms up), in
  ``--distributed-repeats`` rounds (default 3) in which the three configurations take turns;
  the tables give the medians of the rounds, which a shared machine needs (one round's
  efficiency moved between 63% and 85% for the same code); about 1 minute a round on 2 cores.

mujoco and scipy are needed only for the reference rows (``pip install -e '.[bench]'``);
without them those rows say so. Timings are medians of ``--repeats`` runs after a warm-up.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

HORIZON = 70
SECTIONS = ("rollout", "dual", "iteration", "train", "sampler", "scaling", "mujoco", "rbd")
SECTIONS += ("distributed", "machine", "crossover", "helpers")  # processes; using a machine


def _preparse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sections", default=",".join(SECTIONS))
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled rows")
    parser.add_argument("--cold-compile", action="store_true", help="fresh inductor cache")
    parser.add_argument(
        "--scaling-samples", default="100,1000,10000,100000", help="N of the scaling rows"
    )
    parser.add_argument(
        "--scaling-processes",
        type=int,
        default=3,
        help="fresh processes per scaling point (median and best are reported)",
    )
    parser.add_argument(
        "--distributed-samples", type=int, default=80_000, help="N of the distributed rows"
    )
    parser.add_argument(
        "--distributed-repeats",
        type=int,
        default=3,
        help="rounds of the distributed rows (the configurations alternate; medians reported)",
    )
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)  # one scaling point
    parser.add_argument(
        "--machine-iterations",
        type=int,
        default=10,
        help="iterations of the machine section's runs",
    )
    parser.add_argument(
        "--machine-samples", default="800,80000", help="N of the machine section's core split"
    )
    parser.add_argument(
        "--crossover-samples", default="800,3200,12800,51200", help="N of the crossover rows"
    )
    parser.add_argument(
        "--helpers-samples", default="800,3000,10000,30000", help="N of the helpers rows"
    )
    parser.add_argument("--machine-child", default=None, help=argparse.SUPPRESS)  # one process
    parser.add_argument(
        "--baseline", default=None, help="train: also run the job from this checkout, alternating"
    )
    parser.add_argument("--train-threads", default="1,2", help="train: OMP_NUM_THREADS values")
    parser.add_argument("--train-repeats", type=int, default=1, help="train: runs per variant")
    parser.add_argument(
        "--sampler-load", default=None, help="sampler: busy processes beside (default 0,cores)"
    )
    parser.add_argument("--sampler-child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.scaling_processes < 1:
        parser.error(f"--scaling-processes must be at least 1, got {args.scaling_processes}")
    return args


ARGS = _preparse()
if ARGS.cold_compile and ARGS.child is None:
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="inductor-cold-")

import numpy as np  # noqa: E402
import torch  # noqa: E402  (after the cache directory is chosen)

from pireps_torch.algorithms import PIREPS  # noqa: E402
from pireps_torch.algorithms.dual import solve_dual  # noqa: E402
from pireps_torch.algorithms.features import state_features  # noqa: E402
from pireps_torch.algorithms.values import path_values  # noqa: E402
from pireps_torch.policies import LinearGaussianPolicy  # noqa: E402
from pireps_torch.rollout import rollout  # noqa: E402
from pireps_torch.tasks import SwingUpTask  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))


# ----------------------------------------------------------------------------- helpers


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _clock(fn, device: str) -> tuple[float, object]:
    _sync(device)
    start = time.perf_counter()
    out = fn()
    _sync(device)
    return time.perf_counter() - start, out


def _median_time(fn, repeats: int, device: str) -> float:
    return statistics.median(_clock(fn, device)[0] for _ in range(repeats))


def _setup(num_links: int, device: str, dtype: str, compile: bool = False):
    task = SwingUpTask(
        num_links=num_links,
        torque_limit=5.0 * num_links,
        device=device,
        dtype=dtype,
        compile=compile,
    )
    policy = LinearGaussianPolicy(
        horizon=task.horizon,
        state_dim=task.state_dim,
        action_dim=task.action_dim,
        device=device,
        dtype=dtype,
    )
    return task, policy


def _table(header: list[str], rows: list[list[str]]) -> None:
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print(flush=True)


def _rate(value: float) -> str:
    return f"{value / 1e6:.2f} M" if value >= 1e6 else f"{value / 1e3:.0f} k"


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = (
        "n/a" if not hasattr(os, "getloadavg") else "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    )
    return (
        f"torch {torch.__version__}, Python {platform.python_version()}, {model}, "
        f"{os.cpu_count()} cores, {torch.get_num_threads()} torch threads, load average {load}"
    )


# ----------------------------------------------------------------------------- rollouts


def _mujoco(num_links: int):
    try:
        from mujoco_reference import MujocoChain

        return MujocoChain(num_links=num_links, dt=0.066, torque_limit=5.0 * num_links, nthread=2)
    except ImportError:
        return None


def bench_rollouts(device: str, repeats: int, quick: bool, compiled: bool) -> None:
    sizes = (800,) if quick else (800, 80_000)
    print(f"## Rollouts (T = {HORIZON}, semi-implicit Euler, 10 substeps, device {device})\n")
    rows, compile_rows = [], []
    for links in (2, 4):
        name = {2: "double", 4: "quad"}[links]
        chain = _mujoco(links)
        for num in sizes:
            # The reference: our float64 controls and x_0, replayed open loop by MuJoCo.
            task, policy = _setup(links, device, "float64")
            traj = rollout(
                task, policy, num, generator=torch.Generator(device=device).manual_seed(0)
            )
            x0, controls = traj.states[0].cpu().numpy(), traj.controls.cpu().numpy()
            mj_rate, agree = None, "n/a"
            if chain is not None:
                # Chunks of 10 000 rollouts keep MuJoCo's per-substep output (N, 700, nstate)
                # to a few hundred MB; the inputs are prepared before the clock starts.
                chunks = [slice(i, i + 10_000) for i in range(0, num, 10_000)]
                inputs = [
                    (chain.initial_states(x0[c]), chain.controls(controls[:, c])) for c in chunks
                ]
                chain.run(inputs[0][0][:8], inputs[0][1][:8])  # warm the thread pool
                seconds = []
                for _ in range(1 if num > 10_000 else repeats):
                    start = time.perf_counter()
                    parts = [
                        chain.states(chain.run(*inp), x0[c])
                        for inp, c in zip(inputs, chunks, strict=True)
                    ]
                    seconds.append(time.perf_counter() - start)
                del inputs
                reference = torch.from_numpy(np.concatenate(parts, axis=1))  # (T+1, N, 2n)
                mj_rate = num * HORIZON / statistics.median(seconds)
                agree = f"{float((reference - traj.states.cpu()).abs().max()):.1e}"
                rows.append(
                    [
                        name,
                        f"{num:,}",
                        "float64",
                        "mujoco.rollout (2 threads)",
                        _rate(mj_rate),
                        "1.0×",
                        "–",
                    ]
                )
            for dtype in ("float32", "float64"):
                for fused in (False, True) if compiled else (False,):
                    task, policy = _setup(links, device, dtype, compile=fused)
                    gen = torch.Generator(device=device).manual_seed(1)
                    sample = partial(rollout, task, policy, num, generator=gen)
                    first, _ = _clock(sample, device)
                    steady = _median_time(sample, repeats, device)
                    rate = num * HORIZON / steady
                    # Agreement with MuJoCo of this dtype's dynamics under the same controls.
                    if chain is not None:
                        ours = task.dynamics
                        x = traj.states[0].to(ours.dtype)
                        worst = 0.0
                        for t in range(HORIZON):
                            x = ours.step(t, x, traj.controls[t].to(ours.dtype))
                            worst = max(
                                worst, float((x.double().cpu() - reference[t + 1]).abs().max())
                            )
                        agree = f"{worst:.1e}"
                    label = "ours, torch.compile" if fused else "ours, eager"
                    ratio = "–" if mj_rate is None else f"{rate / mj_rate:.1f}×"
                    rows.append([name, f"{num:,}", dtype, label, _rate(rate), ratio, agree])
                    if not fused:
                        eager_s = steady
                    else:
                        saved = eager_s - steady
                        even = f"{(first - steady) / saved:.0f}" if saved > 0 else "never"
                        compile_rows.append(
                            [
                                name,
                                f"{num:,}",
                                dtype,
                                f"{first - steady:.1f}",
                                f"{eager_s:.3f}",
                                f"{steady:.3f}",
                                even,
                            ]
                        )
    _table(
        [
            "chain",
            "N",
            "dtype",
            "simulator",
            "control steps/s",
            "vs MuJoCo",
            "max \\|Δx\\| vs MuJoCo",
        ],
        rows,
    )
    if compile_rows:
        print(
            "torch.compile: the first rollout's extra seconds (batches below "
            "8192 and from 8192 on compile separately), and after how many rollouts the "
            "compiled dynamics have paid for it:\n"
        )
        _table(
            [
                "chain",
                "N",
                "dtype",
                "compile s",
                "eager rollout s",
                "compiled rollout s",
                "break-even rollouts",
            ],
            compile_rows,
        )


# ----------------------------------------------------------------------------- mujoco

# The MuJoCo models timed: (name in the table, conf/task/<config>.yaml).
MUJOCO_MODELS = (
    ("double link (MJCF)", "double_link_mujoco"),
    ("pusher arm, 7 DoF", "pusher_reach"),
    ("acrobot (dm_control)", "acrobot"),
)


def _mujoco_task(config: str):
    """The RobotTask of conf/task/<config>.yaml, or None when its model's package is missing."""
    from omegaconf import OmegaConf

    from pireps_torch.tasks.robot import RobotTask
    from pireps_torch.validation import ConfigError

    conf = Path(__file__).resolve().parents[1] / "conf" / "task"
    keys = OmegaConf.to_container(OmegaConf.load(conf / "mujoco.yaml"))
    keys.update(OmegaConf.to_container(OmegaConf.load(conf / f"{config}.yaml")))
    for key in ("_target_", "defaults", "dtype", "device"):
        keys.pop(key, None)
    try:
        return RobotTask(**keys)
    except ConfigError as err:
        print(f"({config}: {err})\n")
        return None


def _naive_mj_step_loop(task, policy, x0, noise) -> np.ndarray:
    """The plain Python loop: per trajectory and control step, the feedback in numpy and
    ``frame_skip`` calls of ``mujoco.mj_step``."""
    import mujoco

    dyn = task.dynamics
    model, fs = dyn.model, dyn.frame_skip
    nq, nv = dyn.nq, dyn.nv
    low, high = dyn._ctrl_low64.numpy(), dyn._ctrl_high64.numpy()
    offset, gain = policy.offset.numpy(), policy.gain.numpy()
    x0, noise = x0.numpy(), noise.numpy()
    final = np.empty_like(x0)
    for i in range(x0.shape[0]):
        data = mujoco.MjData(model)
        x = x0[i]
        for t in range(noise.shape[0]):
            data.qpos[:], data.qvel[:], data.act[:] = x[:nq], x[nq : nq + nv], x[nq + nv :]
            data.qacc_warmstart[:] = 0.0
            data.ctrl[:] = np.clip(offset[t] + gain[t] @ x + noise[t, i], low, high)
            for _ in range(fs):
                mujoco.mj_step(model, data)
            x = np.concatenate((data.qpos, data.qvel, data.act))
        final[i] = x
    return final


def _mujoco_rows(name: str, config: str, num: int, repeats: int) -> list[list[str]]:
    """The four rows of one model (none when its package is missing)."""
    rows: list[list[str]] = []
    task = _mujoco_task(config)
    if task is None:
        return rows
    dyn, horizon = task.dynamics, task.horizon
    policy = LinearGaussianPolicy(
        horizon=horizon, state_dim=task.state_dim, action_dim=task.action_dim
    )
    gen = torch.Generator().manual_seed(0)
    policy.gain.normal_(generator=gen).mul_(0.01)
    traj = rollout(
        task, policy, num, generator=torch.Generator().manual_seed(1), deterministic=True
    )  # ũ = μ_t(x) + ε: the loops below recompute μ_t
    x0, noise = traj.states[0], traj.noise  # ε, (T, N, m)

    def closed_loop():
        x = x0
        for t in range(horizon):
            x = dyn.step(t, x, policy.mean(t, x) + noise[t])
        return x

    control = np.ascontiguousarray(
        np.repeat(dyn.saturate(traj.controls).numpy().transpose(1, 0, 2), dyn.frame_skip, axis=1)
    )
    state0 = dyn.full_states(0, x0.numpy())
    models = [dyn.model] * num
    out = np.empty((num, horizon * dyn.frame_skip, dyn.nstate))
    sensors = np.empty((num, horizon * dyn.frame_skip, dyn.model.nsensordata))

    def open_loop():
        dyn._pool.rollout(
            models,
            dyn._data,
            state0,
            control,
            skip_checks=True,
            nstep=horizon * dyn.frame_skip,
            state=out,
            sensordata=sensors,
        )
        return out

    full = _median_time(lambda: rollout(task, policy, num, generator=gen), repeats, "cpu")
    closed = _median_time(closed_loop, repeats, "cpu")
    opened = _median_time(open_loop, repeats, "cpu")
    naive, final = _clock(lambda: _naive_mj_step_loop(task, policy, x0, noise), "cpu")
    gap_open = float(np.abs(out[:, -1, 1:] - closed_loop().numpy()).max())
    gap_naive = float(np.abs(final - closed_loop().numpy()).max())
    steps = num * horizon
    label = f"{name}, T = {horizon} × {dyn.frame_skip}"
    for method, seconds, gap in (
        ("`mujoco.rollout` open loop, one call", opened, "–"),
        ("closed loop, `MujocoDynamics.step` per control step", closed, f"{gap_open:.0e}"),
        ("closed loop, full `rollout` (noise, densities, rewards)", full, "–"),
        ("naive Python `mj_step` loop, closed loop", naive, f"{gap_naive:.0e}"),
    ):
        rows.append([label, method, _rate(steps / seconds), f"{opened / seconds:.2f}×", gap])
    return rows


def bench_mujoco(repeats: int, quick: bool, num: int = 800) -> None:
    """Closed-loop batched MuJoCo rollouts against one open-loop ``mujoco.rollout`` call of
    the same controls (the upper bound) and a naive Python ``mj_step`` loop, at N = 800."""
    try:
        from pireps_torch.dynamics.mujoco import default_threads
    except ImportError:
        print("## MuJoCo\n\n(mujoco is not installed: pip install -e '.[mujoco]')\n")
        return
    threads = default_threads()
    print(f"## MuJoCo rollouts (N = {num}, float64, {threads} MuJoCo threads)\n")
    print(
        "Control steps per second (N·T / s) of the same controls three ways; the closed loop "
        "evaluates the linear feedback in torch between one `mujoco.rollout` call per control "
        "step, the open loop is one call over all T·frame_skip steps (no feedback possible), "
        "the naive loop calls `mj_step` from Python per trajectory.\n"
    )
    rows = []
    for name, config in MUJOCO_MODELS[:1] if quick else MUJOCO_MODELS:
        rows += _mujoco_rows(name, config, num, repeats)
    _table(["model", "rollouts", "control steps/s", "vs open loop", "max \\|Δx_T\\|"], rows)


# ----------------------------------------------------------------------------- duals


def _iteration_duals(device: str, num_samples: int = 800, warmup: int = 5):
    """Values (T, N) and standardised features (T, N, d) of a mid-training double-link iteration."""
    task, policy = _setup(2, device, "float64")
    algorithm = PIREPS(num_samples=num_samples)
    gen = torch.Generator(device=device).manual_seed(0)
    state = algorithm.init_state()
    for _ in range(warmup):
        traj = rollout(task, policy, num_samples, generator=gen)
        state, _ = algorithm.update(task, policy, traj, state)
    traj = rollout(task, policy, num_samples, generator=gen)
    values = path_values(traj, task.temperature)
    features = state_features(traj.states[:-1].to(torch.float64))
    return values, features, algorithm.kl_bound


def _identity_errors(weights: torch.Tensor, features: torch.Tensor, kl_bound: float, active):
    """Worst |KL − ε| over the active problems and worst standardised feature error."""
    n = weights.shape[-1]
    kl = (weights * torch.log(weights * n).nan_to_num(neginf=0.0)).sum(-1)
    kl_error = (kl - kl_bound).abs()
    kl_error = torch.where(active, kl_error, (kl - kl_bound).clamp_min(0))
    mean = features.mean(dim=1)
    std = features.std(dim=1, correction=0)
    std = torch.where(std > 0, std, torch.ones_like(std))
    feat = (((weights[:, :, None] * features).sum(1) - mean) / std).abs().amax(-1)
    return float(kl_error.max()), float(feat.max())


def _scipy_duals(values: torch.Tensor, features: torch.Tensor, kl_bound: float) -> torch.Tensor:
    """The plain (θ, η) dual per step with scipy L-BFGS-B and its analytic gradient."""
    import numpy as np
    from scipy.optimize import minimize
    from scipy.special import logsumexp

    weights = []
    for a, phi in zip(values.cpu().numpy(), features.cpu().numpy(), strict=True):
        n, d = phi.shape
        phi_hat = phi.mean(0)

        def dual(x, a=a, phi=phi, phi_hat=phi_hat, n=n, d=d):
            theta, v = x[:d], 1.0 + x[d]
            z = (a - phi @ theta) / v
            lse = logsumexp(z) - math.log(n)
            w = np.exp(z - logsumexp(z))
            g = v * lse + x[d] * kl_bound + theta @ phi_hat
            grad = np.concatenate([phi_hat - w @ phi, [lse + kl_bound - w @ z]])
            return g, grad

        x0 = np.concatenate([np.zeros(d), [1.0]])
        bounds = [(None, None)] * d + [(0.0, None)]
        res = minimize(dual, x0, jac=True, method="L-BFGS-B", bounds=bounds)
        theta, v = res.x[:d], 1.0 + res.x[d]
        z = (a - phi @ theta) / v
        weights.append(np.exp(z - logsumexp(z)))
    return torch.tensor(np.stack(weights), dtype=torch.float64)


def bench_dual(device: str, repeats: int, quick: bool) -> None:
    values, features, eps = _iteration_duals(device)
    horizon, num, dim = features.shape
    print(
        f"## The {horizon} step duals of one double-link iteration "
        f"(N = {num}, {dim} features, |A| up to {float(values.abs().max()):.1e}, float64)\n"
    )
    rows = []
    seconds = _median_time(lambda: solve_dual(values, features, kl_bound=eps), repeats, device)
    sol = solve_dual(values, features, kl_bound=eps)
    kl_err, feat_err = _identity_errors(sol.weights, features, eps, sol.bound_active)
    rows.append(
        [
            "ours: batched Newton (default)",
            f"{seconds:.3f}",
            "1×",
            f"{kl_err:.1e}",
            f"{feat_err:.1e}",
            f"{int(sol.iterations.max())}, {int(sol.fallback.sum())}",
        ]
    )
    ours = seconds
    try:
        seconds, weights = _clock(lambda: _scipy_duals(values, features, eps), "cpu")
        kl_err, feat_err = _identity_errors(weights, features.cpu(), eps, sol.bound_active.cpu())
        rows.append(
            [
                "scipy L-BFGS-B per step, plain (θ, η), analytic gradient",
                f"{seconds:.2f}",
                f"{seconds / ours:.0f}×",
                f"{kl_err:.1e}",
                f"{feat_err:.1e}",
                "–",
            ]
        )
    except ImportError:
        rows.append(["scipy L-BFGS-B per step", "scipy not installed", "", "", "", ""])
    if not quick:
        seconds, sol = _clock(  # the default budget of 200 iterations per step
            lambda: solve_dual(values, features, kl_bound=eps, solver="lbfgs"), device
        )
        kl_err, feat_err = _identity_errors(sol.weights, features, eps, sol.bound_active)
        rows.append(
            [
                "torch.optim.LBFGS per step (ours, solver=lbfgs, after its fallbacks)",
                f"{seconds:.2f}",
                f"{seconds / ours:.0f}×",
                f"{kl_err:.1e}",
                f"{feat_err:.1e}",
                f"{int(sol.iterations.max())}, {int(sol.fallback.sum())}",
            ]
        )
    _table(
        [
            "solver",
            "seconds for all",
            "vs ours",
            "worst \\|KL − ε\\|",
            "worst feature error",
            "max iterations, fallbacks",
        ],
        rows,
    )
    _dual_parallel_rows(device, repeats, quick)


class _CountingGroup:
    """A SampleGroup that counts its collective calls and the bytes each one sends."""

    def __init__(self, group) -> None:
        self.group, self.rank, self.size = group, group.rank, group.size
        self.calls = self.bytes = 0

    def _count(self, x: torch.Tensor) -> None:
        self.calls += 1
        self.bytes += x.numel() * x.element_size()

    def sum(self, x: torch.Tensor) -> torch.Tensor:
        self._count(x)
        return self.group.sum(x)

    def max(self, x: torch.Tensor) -> torch.Tensor:
        self._count(x)
        return self.group.max(x)

    def broadcast(self, x: torch.Tensor) -> torch.Tensor:
        self._count(x)
        return self.group.broadcast(x)


def _dual_parallel_worker(rank: int, size: int, path: str, repeats: int) -> None:
    """One of ``size`` gloo processes (one thread each) solving its consecutive share."""
    import torch.distributed as dist

    from pireps_torch.distributed import ProcessGroup

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{path}.init", rank=rank, world_size=size)
    data = torch.load(path, weights_only=True)
    values, features, eps = data["values"], data["features"], float(data["eps"])
    n = values.shape[1]
    lo, hi = rank * n // size, (rank + 1) * n // size
    group = ProcessGroup()
    counting = _CountingGroup(group)
    solution = solve_dual(values[:, lo:hi], features[:, lo:hi], kl_bound=eps, group=counting)
    seconds = []
    for _ in range(repeats):
        dist.barrier()
        start = time.perf_counter()
        solve_dual(values[:, lo:hi], features[:, lo:hi], kl_bound=eps, group=group)
        seconds.append(time.perf_counter() - start)
    result = {
        "weights": solution.weights,
        "iterations": solution.iterations,
        "fallback": solution.fallback,
        "bound_active": solution.bound_active,
        "seconds": torch.tensor(seconds),
        "calls": counting.calls,
        "bytes": counting.bytes,
    }
    torch.save(result, f"{path}.rank{rank}")
    dist.destroy_process_group()


def _dual_parallel_rows(device: str, repeats: int, quick: bool, size: int = 2) -> None:
    """P gloo processes (one thread each) against one process on all N samples."""
    import torch.multiprocessing as mp

    num = 8_000 if quick else 80_000
    values, features, eps = _iteration_duals(device, num_samples=num, warmup=1)
    values, features = values.cpu(), features.cpu()
    horizon, _, dim = features.shape
    print(
        f"## Data-parallel: the {horizon} step duals of one double-link iteration at "
        f"N = {num} ({dim} features), {size} gloo processes against one (CPU)\n"
    )
    rows, single = [], None
    before = torch.get_num_threads()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        seconds = _median_time(lambda: solve_dual(values, features, kl_bound=eps), repeats, "cpu")
        single = single or solve_dual(values, features, kl_bound=eps)
        rows.append([f"1 process, {threads} thread(s)", f"{seconds:.2f}", seconds, "–", "–", "–"])
    torch.set_num_threads(before)
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "duals.pt")
        torch.save({"values": values, "features": features, "eps": eps}, path)
        mp.spawn(_dual_parallel_worker, args=(size, path, repeats), nprocs=size, join=True)
        parts = [torch.load(f"{path}.rank{r}", weights_only=True) for r in range(size)]
    weights = torch.cat([part["weights"] for part in parts], dim=-1)
    seconds = float(parts[0]["seconds"].median())
    relative = float(((weights - single.weights).abs() / single.weights.clamp_min(1e-300)).max())
    kl_err, feat_err = _identity_errors(weights, features, eps, single.bound_active)
    same = bool(torch.equal(parts[0]["iterations"], single.iterations))
    rows.append(
        [
            f"{size} processes × 1 thread (gloo)",
            f"{seconds:.2f}",
            seconds,
            f"{parts[0]['calls']}, {parts[0]['bytes'] / 1e6:.2f} MB",
            f"{relative:.1e}; {kl_err:.1e}, {feat_err:.1e}",
            "yes" if same else "no",
        ]
    )
    one_thread = rows[0][2]
    _table(
        [
            "run",
            "seconds",
            "vs 1 process, 1 thread",
            "collectives per solve, bytes sent per process",
            "max \\|Δw\\|/w vs 1 process; worst \\|KL − ε\\|, feature error",
            "same iterations",
        ],
        [[*row[:2], f"{one_thread / row[2]:.2f}×", *row[3:]] for row in rows],
    )
    k = dim
    per_problem = 1 + (k + 2) * (k + 3) // 2 + 2 * k + 9
    print(
        f"Per Newton iteration: 3 collectives (max of the logits, sum of the Gram matrices' "
        f"upper triangles, broadcast of the replicated state), {per_problem} float64 = "
        f"{8 * per_problem} bytes per unfinished problem (k = {k}); "
        f"mean {float(single.iterations.double().mean()):.1f}, "
        f"max {int(single.iterations.max())} iterations per problem.\n"
    )


# ----------------------------------------------------------------------------- iterations


def _iteration_phases(task, policy, num: int, repeats: int, device: str, warmup: int = 3):
    """Median seconds of rollout, dual, fit and the whole of one iteration, and the last metrics."""
    algorithm = PIREPS(num_samples=num)
    gen = torch.Generator(device=device).manual_seed(0)
    state = algorithm.init_state()
    for _ in range(warmup):
        state, _ = algorithm.update(task, policy, rollout(task, policy, num, generator=gen), state)
    phases: dict[str, list[float]] = {"rollout": [], "dual": [], "fit": [], "total": []}
    metrics: dict[str, float] = {}
    for _ in range(repeats):
        seconds, traj = _clock(partial(rollout, task, policy, num, generator=gen), device)
        update, (state, metrics) = _clock(
            partial(algorithm.update, task, policy, traj, state), device
        )
        phases["rollout"].append(seconds)
        phases["dual"].append(metrics["time/dual"])
        phases["fit"].append(metrics["time/fit"])
        phases["total"].append(seconds + update)
    return {k: statistics.median(v) for k, v in phases.items()}, metrics


def bench_iteration(device: str, repeats: int, compiled: bool) -> None:
    print("## One step-based PI-REPS iteration, double link, N = 800 (seconds)\n")
    rows = []
    for fused in (False, True) if compiled else (False,):
        task, policy = _setup(2, device, "float64", compile=fused)
        compile_s, _ = _clock(
            partial(rollout, task, policy, 8, generator=torch.Generator(device=device)), device
        )
        phases, m = _iteration_phases(task, policy, 800, max(repeats, 5), device)
        rows.append(
            ["torch.compile" if fused else "eager (default)"]
            + [f"{phases[k]:.4f}" for k in ("rollout", "dual", "fit", "total")]
            + [
                f"{m['dual/kl_error_max']:.0e} / {m['dual/feature_error_max']:.0e}",
                f"{compile_s:.1f}" if fused else "–",
            ]
        )
    _table(
        [
            "dynamics",
            "rollout",
            "dual",
            "fit",
            "total",
            "dual \\|KL−ε\\| / feature error",
            "compile s (once)",
        ],
        rows,
    )


REPO = Path(__file__).resolve().parent.parent

# Runs `pireps-train` from the checkout in argv[1] with the rest of argv as overrides: that
# tree's package and its conf/ (as `pireps_torch.conf`, which an editable install of another
# checkout would otherwise supply).
_TRAIN_FROM_TREE = """
import importlib.util, sys
root = sys.argv.pop(1)
sys.path.insert(0, root)
import pireps_torch
spec = importlib.util.spec_from_file_location(
    "pireps_torch.conf", root + "/conf/__init__.py", submodule_search_locations=[root + "/conf"]
)
conf = importlib.util.module_from_spec(spec)
sys.modules["pireps_torch.conf"] = conf
spec.loader.exec_module(conf)
assert pireps_torch.__file__.startswith(root), pireps_torch.__file__
from pireps_torch.cli import main
sys.argv[0] = "pireps-train"
main()
"""


def _train_run(tree: Path, threads: int, device: str, fused: bool) -> dict:
    """One default run from ``tree`` in a fresh process: wall and CPU seconds, final metrics."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-c", _TRAIN_FROM_TREE, str(tree), f"hydra.run.dir={out}"]
        cmd += ["progress=false", f"device={device}"] + (["task.compile=true"] if fused else [])
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=out)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        final = {}
        if done.returncode == 0 and (Path(out) / "metrics.json").exists():
            final = json.loads((Path(out) / "metrics.json").read_text()).get("final", {})
        elif done.returncode != 0:
            print(f"<!-- {tree} failed: {done.stderr.strip().splitlines()[-1:]} -->")
    return {"wall": wall, "cpu": cpu, "final": final}


def _final(final: dict) -> str:
    if not final:
        return "failed"
    return (
        f"{final.get('eval/balance_error', float('nan')):.4f} rad, "
        f"{100 * final.get('eval/success_rate', float('nan')):.1f}%, "
        f"J {final.get('eval/pi_objective', float('nan')):.2f}"
    )


def bench_train(device: str, compiled: bool, baseline: str | None, threads: list[int]) -> None:
    print(
        "## The default training run: `pireps-train` (100 iterations, 11 evaluations of 1000 "
        "rollouts, TensorBoard, checkpoints), wall and CPU time of the whole process\n"
    )
    trees = [("this tree", REPO)]
    if baseline is not None:
        trees.insert(0, ("baseline", Path(baseline).resolve()))
    rows = []
    for count in threads:
        for fused in (False, True) if compiled else (False,):
            runs: dict[str, list[dict]] = {name: [] for name, _ in trees}
            for _ in range(ARGS.train_repeats):  # alternating, so drifting load hits both
                for name, tree in trees:
                    runs[name].append(_train_run(tree, count, device, fused))
                    run = runs[name][-1]
                    print(  # as it comes: a long section on a busy machine
                        f"<!-- {name}, {count} thread(s){', compiled' if fused else ''}: "
                        f"{run['wall']:.1f} s wall, {run['cpu']:.1f} s CPU, "
                        f"{_final(run['final'])} -->",
                        flush=True,
                    )
            walls = {name: statistics.median(r["wall"] for r in rs) for name, rs in runs.items()}
            for name, rs in runs.items():
                ratio = "–"
                if baseline is not None and name != "baseline":
                    ratio = f"{walls['baseline'] / walls[name]:.2f}×"
                rows.append(
                    [
                        name,
                        str(count),
                        "task.compile=true (compile included)" if fused else "eager (default)",
                        f"{walls[name]:.1f}",
                        f"{statistics.median(r['cpu'] for r in rs):.1f}",
                        ratio,
                        _final(rs[-1]["final"]),
                    ]
                )
    _table(
        ["tree", "threads", "run", "wall s", "CPU s", "speed-up", "final evaluation (seed 0)"],
        rows,
    )
    print(f"{_machine()}\n")


# ----------------------------------------------------------------------------- sampler


def box_muller_normal(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    """Float64 N(0, 1) as a vectorised transform of ``torch.rand`` (the alternative timed).

    In each block of 16 uniforms u, the first 8 give radii √(−2 log(1 − u)) and the last 8
    angles 2πu, as torch's own CPU kernel pairs them; for sizes that are multiples of 16 the
    values equal ``torch.randn``'s to within an ulp.
    """
    size = math.prod(shape)
    values = torch.rand(size - size % 16, generator=generator, dtype=torch.float64)
    blocks = values.view(-1, 2, 8)
    theta = blocks[:, 1] * (2.0 * math.pi)
    radius = torch.rsub(blocks[:, 0], 1.0).log_().mul_(-2.0).sqrt_()
    torch.mul(radius, torch.cos(theta), out=blocks[:, 0])
    torch.mul(radius, theta.sin_(), out=blocks[:, 1])
    tail = torch.randn(size % 16, generator=generator, dtype=torch.float64)
    return torch.cat([values, tail]).view(shape)


def _sampler_child(spec: str) -> None:
    """One sampler point in this fresh process: the median seconds of both samplers."""
    threads, num = (int(v) for v in spec.split(":"))
    torch.set_num_threads(threads)
    shape, gen = (HORIZON, num, 2), torch.Generator().manual_seed(0)
    draws = {
        "torch.randn": partial(torch.randn, shape, generator=gen, dtype=torch.float64),
        "Box-Muller over torch.rand": partial(box_muller_normal, shape, gen),
    }
    repeats = 15 if num <= 10_000 else 3
    seconds: dict[str, list[float]] = {name: [] for name in draws}
    for draw in draws.values():
        draw()
    for _ in range(repeats):  # alternating
        for name, draw in draws.items():
            seconds[name].append(_clock(draw, "cpu")[0])
    print(json.dumps({name: statistics.median(v) for name, v in seconds.items()}))


def _busy(count: int) -> list[subprocess.Popen]:
    spin = "import time\nwhile True: sum(i * i for i in range(10000))"
    return [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(count)]


def bench_sampler() -> None:
    loads = (
        [0, os.cpu_count() or 1]
        if ARGS.sampler_load is None
        else [int(v) for v in ARGS.sampler_load.split(",")]
    )
    print(
        "## Float64 standard normals: torch.randn beside a vectorised Box–Muller transform "
        "(median ms, one fresh process per row)\n"
    )
    rows = []
    for load in loads:
        busy = _busy(load)
        try:
            for threads in (1, 2):
                for num in (800, 80_000):
                    cmd = [sys.executable, __file__, "--sampler-child", f"{threads}:{num}"]
                    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
                    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
                    if done.returncode != 0:
                        rows.append(
                            [str(load), str(threads), f"(70, {num:,}, 2)", "failed", "", ""]
                        )
                        continue
                    got = json.loads(done.stdout.strip().splitlines()[-1])
                    ours, theirs = got["torch.randn"], got["Box-Muller over torch.rand"]
                    rows.append(
                        [
                            str(load),
                            str(threads),
                            f"(70, {num:,}, 2)",
                            f"{1e3 * ours:.1f}",
                            f"{1e3 * theirs:.1f}",
                            f"{theirs / ours:.2f}",
                        ]
                    )
        finally:
            for process in busy:
                process.kill()
                process.wait()
    _table(
        ["busy processes beside", "threads", "shape", "torch.randn", "Box–Muller", "ratio"], rows
    )


# ----------------------------------------------------------------------------- scaling


def _memory_mb(field: str) -> float:
    """VmRSS (now) or VmHWM (peak) of this process in MiB; unlike ru_maxrss, VmHWM starts
    afresh at exec, so a child does not inherit its parent's peak."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child(spec: str) -> None:
    """One scaling point in this fresh process: prints its JSON line."""
    num, links, device, dtype, fused = spec.split(":")
    num, links = int(num), int(links)
    task, policy = _setup(links, device, dtype, compile=fused == "1")
    rollout(task, policy, 8, generator=torch.Generator(device=device))  # compile, if at all
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    base = _memory_mb("VmRSS")
    # One warm-up iteration, then the second one is measured: the same iteration (and so the
    # same policy, nearly the same duals) at every N; --scaling-processes repeats the point.
    phases, _ = _iteration_phases(task, policy, num, 1, device, warmup=1)
    peak = _memory_mb("VmHWM")
    cuda = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None
    print(json.dumps({**phases, "base_mb": base, "peak_mb": peak, "cuda_peak_mb": cuda}))


def _spec(num: int, links: int, device: str, dtype: str = "float64", fused: bool = False) -> str:
    return f"{num}:{links}:{device}:{dtype}:{int(fused)}"


def _points(specs: list[str]) -> dict[str, dict | None]:
    """Every scaling point in ``--scaling-processes`` fresh processes, taken in rounds (each
    point once per round), so that the machine's speed drifting over the minutes of the
    section does not favour one N. Per point: the median of each phase, the peak memory's
    maximum and the fastest process's total as ``best``; None if a process failed."""
    runs: dict[str, list[dict] | None] = {spec: [] for spec in specs}
    for _ in range(ARGS.scaling_processes):
        for spec in specs:
            if runs[spec] is None:
                continue
            done = subprocess.run(
                [sys.executable, __file__, "--child", spec], capture_output=True, text=True
            )
            if done.returncode != 0:
                runs[spec] = None
                continue
            runs[spec].append(json.loads(done.stdout.strip().splitlines()[-1]))
    points: dict[str, dict | None] = {}
    for spec, done_runs in runs.items():
        if not done_runs:
            points[spec] = None
            continue
        phases = ("rollout", "dual", "fit", "total")
        point = {k: statistics.median(r[k] for r in done_runs) for k in phases}
        point["best"] = min(r["total"] for r in done_runs)
        # the peak and base of one process, the one that grew most
        worst = max(done_runs, key=lambda r: r["peak_mb"] - r["base_mb"])
        point["base_mb"], point["peak_mb"] = worst["base_mb"], worst["peak_mb"]
        cuda = [r["cuda_peak_mb"] for r in done_runs if r["cuda_peak_mb"] is not None]
        point["cuda_peak_mb"] = max(cuda) if cuda else None
        points[spec] = point
    return points


def bench_scaling(device: str, samples: list[int]) -> None:
    print(
        "## Scaling: one iteration against N (double link) and links (N = 800); each point "
        f"the median of {ARGS.scaling_processes} fresh processes, each timing its second "
        "iteration, the points taken in turn\n"
    )
    cases = [(num, 2) for num in samples] + [(800, links) for links in (4, 7)]
    points = _points([_spec(num, links, device) for num, links in cases])
    rows, per_sample = [], []
    for num, links in cases:
        r = points[_spec(num, links, device)]
        if r is None:
            rows.append([f"{num:,}", str(links), "failed", "", "", "", "", ""])
            continue
        per, best = r["total"] / num * 1e6, r["best"] / num * 1e6
        if links == 2:
            per_sample.append((num, per, best))
        mem = f"{r['peak_mb']:.0f} ({r['peak_mb'] - r['base_mb']:.0f})"
        if r["cuda_peak_mb"] is not None:
            mem += f", GPU {r['cuda_peak_mb']:.0f}"
        rows.append(
            [
                f"{num:,}",
                str(links),
                f"{r['total']:.3f}",
                f"{r['rollout']:.3f}",
                f"{r['dual']:.3f}",
                f"{r['fit']:.4f}",
                f"{per:.1f} ({best:.1f})",
                mem,
            ]
        )
    _table(
        [
            "N",
            "links",
            "iteration s",
            "rollout",
            "dual",
            "fit",
            "µs per sample (best process)",
            "peak RSS MB (over the process's start)",
        ],
        rows,
    )
    growth = [
        f"{a:,} → {b:,}: {pb / pa:.2f}× (best {bb / ba:.2f}×)"
        for (a, pa, ba), (b, pb, bb) in itertools.pairwise(per_sample)
    ]
    if growth:
        print(
            "Time per sample, from one N to the next (above 1× is superlinear): "
            + "; ".join(growth)
            + "\n"
        )


# ----------------------------------------------------------------------------- the machine


# Environment variables that would fix a child's threads: removed, so that "torch's default"
# is torch's own choice and threads=auto decides from the machine, not from the caller's shell.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _child_environment() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in _THREAD_VARIABLES}


def _header(header: list[str]) -> None:
    """A Markdown table's head; `_row` prints each row as it is measured (a section that is
    stopped keeps what it printed)."""
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|", flush=True)


def _row(row: list[str]) -> None:
    print("| " + " | ".join(row) + " |", flush=True)


def _load() -> str:
    return f"{os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else "n/a"


def _torch_default_threads() -> int:
    """The intra-op threads a fresh process gets from torch, without OMP_NUM_THREADS."""
    done = subprocess.run(
        [sys.executable, "-c", "import torch; print(torch.get_num_threads())"],
        capture_output=True,
        text=True,
        env=_child_environment(),
        check=True,
    )
    return int(done.stdout.strip())


def _usable_cpus() -> int:
    from pireps_torch.threads import affinity_cpus, cgroup_cpus

    quota = cgroup_cpus()
    cpus = affinity_cpus() or os.cpu_count() or 1
    return max(min(cpus, math.floor(quota)) if quota else cpus, 1)


def _together(commands: list[list[str]], limit_s: float) -> list[float | None]:
    """Start every command at once; each one's wall seconds (None: failed, or stopped at
    ``limit_s``)."""
    env = _child_environment()
    start = time.perf_counter()
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
        for cmd in commands
    ]
    seconds: list[float | None] = [None] * len(procs)
    try:
        while any(p.returncode is None for p in procs):
            for i, proc in enumerate(procs):
                if proc.returncode is None and proc.poll() is not None:
                    seconds[i] = time.perf_counter() - start if proc.returncode == 0 else None
            if time.perf_counter() - start > limit_s:
                break
            time.sleep(0.02)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
    return seconds


class _Burners:
    """``count`` busy processes (a pure-Python loop each) for the life of a ``with`` block."""

    def __init__(self, count: int):
        self.count = count
        self.procs: list[subprocess.Popen] = []

    def __enter__(self):
        self.procs = [
            subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.count)
        ]
        time.sleep(1.0)  # let them start spinning
        return self

    def __exit__(self, *exc):
        for proc in self.procs:
            proc.kill()
            proc.wait()


def _default_job(out: str, threads: int | str, iterations: int) -> list[str]:
    """The default ``pireps-train`` job, shortened to ``iterations`` (evaluated at 0 and at the
    end, 1000 rollouts each, checkpointed at the end)."""
    return [
        sys.executable,
        "-m",
        "pireps_torch.cli",
        f"hydra.run.dir={out}",
        f"iterations={iterations}",
        f"eval_every={iterations}",
        f"checkpoint_every={iterations}",
        "progress=false",
        f"threads={threads}",
    ]


def _jobs(threads: int | str, iterations: int, count: int, limit_s: float) -> list[float | None]:
    with tempfile.TemporaryDirectory() as out:
        commands = [_default_job(f"{out}/{i}", threads, iterations) for i in range(count)]
        return _together(commands, limit_s)


def _fmt(seconds: list[float | None], limit_s: float) -> tuple[str, float | None]:
    """'a / b' seconds of the runs (">limit" for a stopped one) and the slowest (None if any
    was stopped or failed)."""
    text = " / ".join(f"{s:.1f}" if s is not None else f"> {limit_s:.0f}" for s in seconds)
    return text, (max(seconds) if all(s is not None for s in seconds) else None)


def _ratio(slowest: float | None, limit_s: float, base: float) -> str:
    return f"{slowest / base:.2f}×" if slowest is not None else f"> {limit_s / base:.1f}×"


def _machine_runs(iterations: int) -> None:
    default = _torch_default_threads()
    cpus = _usable_cpus()
    burners = 3 * (os.cpu_count() or 1)
    print(
        f"### The default job, {iterations} iterations (2 evaluations of 1000 rollouts), wall "
        f"time of the whole `pireps-train` process; torch's default is {default} threads, "
        f"`threads=auto` decides (one at N = 800); {cpus} CPUs usable\n"
    )
    _header(["threads", "scenario", "load at start", "wall s", "vs alone", "vs best alone"])
    quiet: dict[str, float] = {}
    for label, threads in ((f"torch default ({default})", default), ("threads=auto", "auto")):
        load = _load()
        (alone,) = _jobs(threads, iterations, 1, 600)
        if alone is None:
            _row([label, "alone", load, "failed", "", ""])
            continue
        quiet[label] = alone
        _row([label, "alone", load, f"{alone:.1f}", "1.00×", ""])
    if not quiet:
        print()
        return
    best = min(quiet.values())
    scenarios = [("two at once", 2, 0), (f"beside {burners} busy processes", 1, burners)]
    for scenario, count, busy in scenarios:
        for label, threads in ((f"torch default ({default})", default), ("threads=auto", "auto")):
            if label not in quiet:
                continue
            # a run that collapses is stopped at 6× its quiet time: enough to say it missed
            limit = 6 * quiet[label] + 5
            with _Burners(busy):
                load = _load()
                seconds = _jobs(threads, iterations, count, limit)
            text, slowest = _fmt(seconds, limit)
            base, fastest = _ratio(slowest, limit, quiet[label]), _ratio(slowest, limit, best)
            _row([label, scenario, load, text, base, fastest])
    print()
    print(
        "Targets: two jobs at once ≤ 1.5× one alone each; beside 3× as many busy processes as "
        "cores ≤ 4× the quiet time (a fair share is 3× or more).\n"
    )


def _machine_child(spec: str) -> None:
    """``N:threads:iterations``: this process's threads set first, one warm-up iteration at
    N = 800, then seconds per iteration (rollout + update) at N, as a JSON line."""
    num, threads, iterations = (int(v) for v in spec.split(":"))
    torch.set_num_threads(threads)
    task, policy = _setup(2, "cpu", "float64")
    gen = torch.Generator().manual_seed(0)
    _, spare = _setup(2, "cpu", "float64")  # the warm-up updates a policy of its own
    warm = PIREPS(num_samples=800)
    warm.update(task, spare, rollout(task, spare, 800, generator=gen), warm.init_state())
    algorithm = PIREPS(num_samples=num)
    state = algorithm.init_state()
    start = time.perf_counter()
    for _ in range(iterations):
        state, _ = algorithm.update(task, policy, rollout(task, policy, num, generator=gen), state)
    seconds = (time.perf_counter() - start) / iterations
    print(json.dumps({"num": num, "threads": threads, "seconds": seconds}))


def _iterations_together(specs: list[str], limit_s: float = 600) -> list[float | None]:
    """Seconds per iteration of every ``--machine-child`` spec, all started at once."""
    env = _child_environment()
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--machine-child", spec],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        for spec in specs
    ]
    result: list[float | None] = []
    for proc in procs:
        try:
            out, _ = proc.communicate(timeout=limit_s)
            result.append(json.loads(out.strip().splitlines()[-1])["seconds"])
        except (subprocess.TimeoutExpired, ValueError, IndexError, KeyError):
            proc.kill()
            proc.wait()
            result.append(None)
    return result


def _cores_split(samples: list[int]) -> None:
    k = _usable_cpus()
    print(
        f"### One run over all {k} cores, or {k} runs one core each (double link, one PI-REPS "
        "iteration: rollout and update, seconds per iteration of each process)\n"
    )
    _header(
        [
            "N",
            "load at start",
            f"one {k}-thread run",
            f"{k} one-thread runs at once",
            f"throughput of the {k} runs against the one",
        ]
    )
    for num in samples:
        iterations = 5 if num <= 10_000 else 1
        load = _load()
        (wide,) = _iterations_together([f"{num}:{k}:{iterations}"])
        narrow = _iterations_together([f"{num}:1:{iterations}"] * k)
        if wide is None or None in narrow:
            _row([f"{num:,}", load, "failed", "", ""])
            continue
        each = " / ".join(f"{s:.3f}" for s in narrow)
        _row([f"{num:,}", load, f"{wide:.3f}", each, f"{k * wide / max(narrow):.2f}×"])
    print()


def bench_machine(iterations: int, samples: list[int]) -> None:
    """How to use a machine: the default job alone, two at once and beside busy processes,
    with torch's default threads and with the thread policy; and the cores used by one run
    with many threads against as many one-thread runs."""
    print("## How to use a machine\n")
    _machine_runs(iterations)
    _cores_split(samples)


def bench_crossover(samples: list[int], rounds: int = 2) -> None:
    """Where a second thread starts to pay: one iteration at N with one thread and with every
    usable CPU, each in a fresh process alone, in ``rounds`` rounds (the faster of each)."""
    k = _usable_cpus()
    print(
        f"## Threads against N: seconds per iteration (double link), 1 and {k} threads, each "
        f"alone in a fresh process, the faster of {rounds} rounds\n"
    )
    _header(["N", "load at start", "1 thread", f"{k} threads", f"speed-up of {k} threads"])
    for num in samples:
        iterations = 3 if num <= 10_000 else 1
        load = _load()
        runs: dict[int, list[float]] = {1: [], k: []}
        for _ in range(rounds):
            for threads in runs:
                (seconds,) = _iterations_together([f"{num}:{threads}:{iterations}"])
                if seconds is not None:
                    runs[threads].append(seconds)
        if not runs[1] or not runs[k]:
            _row([f"{num:,}", load, "failed", "", ""])
            continue
        one, many = min(runs[1]), min(runs[k])
        _row([f"{num:,}", load, f"{one:.3f}", f"{many:.3f}", f"{one / many:.2f}×"])
    print()


def _alternating(forms: dict[int, object], rounds: int, calls: int) -> dict[int, float]:
    """Median seconds per call of each form (helper count → a function), the forms taking
    turns in every round, each with its own helper threads."""
    from pireps_torch.threads import set_helper_threads

    seconds: dict[int, list[float]] = {h: [] for h in forms}
    for _ in range(rounds):
        for helpers, fn in forms.items():
            set_helper_threads(helpers)
            fn()  # the helpers started, the buffers warm
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            seconds[helpers].append((time.perf_counter() - start) / calls)
    set_helper_threads(0)
    return {h: statistics.median(v) for h, v in seconds.items()}


def _weights_into(weights: dict, key: int, algorithm, batch) -> None:
    """``weights[key]``: the weights of `PIREPS.weights` for ``batch`` (its kept workspace
    reused from call to call, as in a run)."""
    result, _ = algorithm.weights(batch, 1.0, algorithm.init_state())
    weights[key] = result.weights


def bench_helpers(samples: list[int], repeats: int) -> None:
    """The dual's Gram products on one intra-op thread, without and with helper threads."""
    from pireps_torch.algorithms.dual import objective
    from pireps_torch.threads import MAX_HELPERS

    helpers = min(_usable_cpus() - 1, MAX_HELPERS)
    if helpers < 1:
        print("## Helper threads: one usable CPU, nothing to compare\n")
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    rounds = 3 * repeats
    print(
        f"## Helper threads for the dual's Gram products: one intra-op thread, alone and with "
        f"{helpers} helper{'s' if helpers > 1 else ''} (the forms alternate; medians of {rounds} "
        f"rounds; load {_load()} at the start)\n"
    )
    print("### `moments`, (B, 16, 800) design columns with kept buffers, ms per call\n")
    _header(["problems B", "values", "one thread", f"with {helpers}", "gain"])
    g = torch.Generator().manual_seed(0)
    full = torch.randn(70, 16, 800, generator=g, dtype=torch.float64)
    logits = 3 * torch.randn(70, 800, generator=g, dtype=torch.float64)
    out, exp_out = torch.empty_like(full), torch.empty_like(logits)
    for batch in (8, 16, 24, 35, 50, 70):
        columns, z = full[:batch], logits[:batch]
        call = partial(objective.moments, columns, z, out=out, exp_out=exp_out)
        times = _alternating({0: call, helpers: call}, rounds, 100)
        one, split = times[0] * 1e3, times[helpers] * 1e3
        _row(
            [
                str(batch),
                f"{columns.numel():,}",
                f"{one:.3f}",
                f"{split:.3f}",
                f"{one / split:.2f}×",
            ]
        )
    print()
    print(
        "### `solve_dual` of one double-link iteration (`PIREPS.weights`: the 70 step duals "
        "and their features), seconds\n"
    )
    _header(["N", "one thread", f"with {helpers}", "gain", "same weights"])
    for num in samples:
        task, policy = _setup(2, "cpu", "float64")
        batch = rollout(task, policy, num, generator=torch.Generator().manual_seed(1))
        weights: dict[int, torch.Tensor] = {}
        forms = {
            h: partial(_weights_into, weights, h, PIREPS(num_samples=num), batch)
            for h in (0, helpers)
        }
        times = _alternating(forms, rounds, 1)
        same = "yes" if torch.equal(weights[0], weights[helpers]) else "no"
        one, split = times[0], times[helpers]
        _row([f"{num:,}", f"{one:.3f}", f"{split:.3f}", f"{one / split:.2f}×", same])
    print()
    torch.set_num_threads(before)


# ----------------------------------------------------------------------------- rigid-body arm


def _pusher_arm_xml() -> str | None:
    """Gymnasium's Pusher arm alone (7 hinges; the object and goal bodies removed) as MJCF
    text, set up so that MuJoCo's step is our discrete map: Euler (semi-implicit) without
    eulerdamp, no contacts or joint limits, gravity along −z. None without mujoco/gymnasium."""
    try:
        import gymnasium
        import mujoco
    except ImportError:
        return None
    path = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "pusher_v5.xml"
    spec = mujoco.MjSpec.from_file(str(path))
    for name in ("object", "goal"):
        spec.delete(spec.body(name))
    flags = mujoco.mjtDisableBit
    spec.option.disableflags |= int(
        flags.mjDSBL_CONTACT | flags.mjDSBL_LIMIT | flags.mjDSBL_EULERDAMP
    )
    spec.option.gravity = [0.0, 0.0, -9.81]
    spec.option.timestep = 0.005
    return spec.to_xml()


def _mujoco_arm(model, data, pool, q, qd, u, substeps: int):
    """MuJoCo's q̈ (mj_forward in a loop) and one control step (mujoco.rollout) at the states
    q, qd (N, n) under controls u (N, k): two callables and rollout's inputs."""
    import mujoco
    from mujoco import rollout as mj_rollout

    num, n = q.shape

    def forward_loop():
        out = np.empty((num, n))
        for i in range(num):
            data.qpos[:], data.qvel[:], data.ctrl[:] = q[i], qd[i], u[i]
            mujoco.mj_forward(model, data)
            out[i] = data.qacc
        return out

    state = np.zeros((num, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    state[:, 1 : 1 + n], state[:, 1 + n : 1 + 2 * n] = q, qd
    control = np.ascontiguousarray(np.repeat(u[:, None], substeps, axis=1))

    def step():
        out, _ = mj_rollout.rollout(model, pool, state, control)
        return out[:, -1, 1 : 1 + 2 * n]

    return forward_loop, step, state, control


def bench_rbd(device: str, repeats: int, quick: bool, compiled: bool) -> None:
    """The torch-native 7-DoF arm (RigidBodyDynamics) beside MuJoCo on the same model.

    Forward dynamics: q̈ at N random states and controls, ours batched against mj_forward in
    a Python loop (one MjData, the loop's overhead included: that is what a caller pays).
    One control step: 10 semi-implicit Euler substeps of 5 ms, ours against mujoco.rollout
    (2 threads). Ratios are MuJoCo's time over ours (> 1: ours faster), all from this run.
    """
    xml = _pusher_arm_xml()
    if xml is None:
        print("## Rigid-body arm: skipped (needs mujoco and gymnasium)\n")
        return
    import mujoco
    from mujoco import rollout as mj_rollout

    from pireps_torch.dynamics.rigid_body import RigidBodyDynamics

    sizes = (800,) if quick else (800, 80_000)
    substeps = 10
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "pusher_arm.xml"
        path.write_text(xml)
        arm = {
            fused: RigidBodyDynamics(path=path, dt=substeps * 0.005, substeps=substeps,
                                     device=device, compile=fused)
            for fused in ((False, True) if compiled else (False,))
        }  # fmt: skip
        model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    pool = [mujoco.MjData(model) for _ in range(2)]
    n, k = model.nv, model.nu
    print(f"## Rigid-body arm: gymnasium's Pusher arm, {n} hinges, float64, device {device}\n")
    rows, compile_rows = [], []
    for num in sizes:
        g = np.random.default_rng(num)
        q = g.uniform(-np.pi, np.pi, (num, n))
        qd = g.normal(0.0, 2.0, (num, n))
        u = g.uniform(-3.0, 3.0, (num, k))  # beyond the ±2 ctrlrange: the clip is exercised

        mj_forward_loop, mj_step, state, control = _mujoco_arm(
            model, data, pool, q, qd, u, substeps
        )
        mj_rollout.rollout(model, pool, state[:8], control[:8])  # warm the thread pool
        mj_reps = 1 if num > 10_000 else repeats
        mj_acc, mj_next = mj_forward_loop(), mj_step()
        mj_times = {"q̈": _median_time(mj_forward_loop, mj_reps, "cpu"),
                    "step": _median_time(mj_step, mj_reps, "cpu")}  # fmt: skip
        tq, tqd, tu = (torch.from_numpy(a).to(device) for a in (q, qd, u))
        x = torch.cat((tq, tqd), -1)
        for fused, dynamics in arm.items():
            # compile: the step only (forward_dynamics stays eager)
            calls = {"step": lambda d=dynamics, x=x, tu=tu: d.step(0, x, tu)}
            if not fused:
                calls = {
                    "q̈": lambda d=dynamics, q=tq, qd=tqd, u=tu: d.forward_dynamics(q, qd, u),
                    **calls,
                }
            first, _ = _clock(calls["step"], device)
            for what, call in calls.items():
                ours = call().cpu().numpy()
                reference = mj_acc if what == "q̈" else mj_next
                scale = np.abs(reference).max(-1).clip(min=1e-300)
                error = float((np.abs(ours - reference).max(-1) / scale).max())
                steady = _median_time(call, repeats, device)
                label = "ours, torch.compile" if fused else "ours, eager"
                if not fused:
                    mj_label = (
                        "mj_forward loop (1 thread)"
                        if what == "q̈"
                        else "mujoco.rollout (2 threads)"
                    )
                    rows.append([what, f"{num:,}", mj_label, f"{mj_times[what] * 1e3:.1f}",
                                 _rate(num / mj_times[what]), "1.0×", "–"])  # fmt: skip
                rows.append([what, f"{num:,}", label, f"{steady * 1e3:.1f}", _rate(num / steady),
                             f"{mj_times[what] / steady:.2f}×", f"{error:.1e}"])  # fmt: skip
                if fused and what == "step":
                    compile_rows.append([f"{num:,}", f"{first - steady:.1f}"])
    _table(["quantity", "N", "simulator", "ms", "states/s", "speed vs MuJoCo",
            "max relative \\|Δ\\| vs MuJoCo"], rows)  # fmt: skip
    if compile_rows:
        print("torch.compile of the arm's substep: the first step's extra seconds:\n")
        _table(["N", "compile s"], compile_rows)


# ----------------------------------------------------------------------------- distributed


class _CountingGroup:
    """A `SampleGroup` that counts the reductions it passes on (calls and bytes, by kind)."""

    def __init__(self, group) -> None:
        self.group = group
        self.calls = {"sum": 0, "max": 0, "broadcast": 0}
        self.bytes = 0

    rank = property(lambda self: self.group.rank)
    size = property(lambda self: self.group.size)

    def _count(self, kind: str, x: torch.Tensor) -> None:
        self.calls[kind] += 1
        self.bytes += x.numel() * x.element_size()

    def sum(self, x: torch.Tensor) -> torch.Tensor:
        self._count("sum", x)
        return self.group.sum(x)

    def max(self, x: torch.Tensor) -> torch.Tensor:
        self._count("max", x)
        return self.group.max(x)

    def broadcast(self, x: torch.Tensor) -> torch.Tensor:
        self._count("broadcast", x)
        return self.group.broadcast(x)

    def snapshot(self) -> dict:
        return {"calls": dict(self.calls), "bytes": self.bytes}


def _distributed_child(spec: str) -> None:
    """One process of a ``distributed`` row (RANK, WORLD_SIZE, MASTER_* in the environment):
    one warm-up iteration at N, then one timed at N; process 0 prints the JSON line."""
    import torch.distributed as dist

    from pireps_torch.distributed import LOCAL, ProcessGroup, shard_generators, sharded_rollout

    _, num, threads = spec.split(":")
    torch.set_num_threads(int(threads))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    group = LOCAL
    if world > 1:
        dist.init_process_group(backend="gloo", init_method="env://")
        group = ProcessGroup()
    task, policy = _setup(2, "cpu", "float64")
    algorithm = PIREPS(num_samples=int(num))
    state = algorithm.init_state()
    gens = shard_generators(0, 2, group)  # the same 2 shards (samples) in every configuration
    extra = {} if world == 1 else {"group": group}
    # The warm-up iteration has the timed one's size: the timed iteration is then a run's
    # steady state (its memory mapped, the dual's workspace held; docs/performance.md).
    warm = sharded_rollout(task, policy, int(num), generators=gens, group=group)
    state, _ = algorithm.update(task, policy, warm, state, **extra)
    if world > 1:
        dist.barrier()
    t0 = time.perf_counter()
    traj = sharded_rollout(task, policy, int(num), generators=gens, group=group)
    t1 = time.perf_counter()
    counted = _CountingGroup(group)
    solve, dual = algorithm.weights, {}

    def weights(*args, **kwargs):  # the dual's share of the counts
        before = counted.snapshot()
        out = solve(*args, **kwargs)
        after = counted.snapshot()
        dual["calls"] = {k: after["calls"][k] - before["calls"][k] for k in after["calls"]}
        dual["bytes"] = after["bytes"] - before["bytes"]
        return out

    algorithm.weights = weights
    state, m = algorithm.update(task, policy, traj, state, group=counted if world > 1 else LOCAL)
    t2 = time.perf_counter()
    update = counted.snapshot()
    seconds = torch.tensor([t1 - t0, m["time/dual"], m["time/fit"], t2 - t0], dtype=torch.float64)
    seconds = group.max(seconds)  # the slowest process sets the pace
    if group.rank == 0:
        out = dict(zip(("rollout", "dual", "fit", "total"), seconds.tolist(), strict=True))
        out.update(
            kl_error=m["dual/kl_error_max"],
            feature_error=m["dual/feature_error_max"],
            newton=m["dual/iterations_max"],
            update_comm=update,
            dual_comm=dual,
            policy={k: v.flatten().tolist() for k, v in policy.state_dict().items()},
        )
        print(json.dumps(out), flush=True)
    if world > 1:
        dist.destroy_process_group()


def _distributed_point(num: int, processes: int, threads: int) -> dict | None:
    """One configuration in fresh processes (a gloo group on 127.0.0.1 when P > 1)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    env.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(processes))
    cmd = [sys.executable, __file__, "--child", f"distributed:{num}:{threads}"]
    children = [
        subprocess.Popen(
            cmd, env={**env, "RANK": str(rank)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        for rank in range(processes)
    ]
    outputs = [child.communicate(timeout=600) for child in children]
    if any(child.returncode for child in children):
        print(f"P = {processes}, {threads} thread(s) failed:\n{outputs[0][1].decode()[-2000:]}")
        return None
    return json.loads(outputs[0][0].decode().strip().splitlines()[-1])


def _median_point(runs: list[dict | None]) -> dict | None:
    """The median of each timed phase over the runs of one configuration (the other
    entries from the run with the median total), or None if any run failed."""
    if not runs or any(run is None for run in runs):
        return None
    phases = ("rollout", "dual", "fit", "total")
    point = dict(sorted(runs, key=lambda run: run["total"])[len(runs) // 2])
    point.update({k: statistics.median(run[k] for run in runs) for k in phases})
    point["totals"] = [run["total"] for run in runs]
    return point


def bench_distributed(num: int, repeats: int = 1) -> None:
    print(
        f"## Data-parallel processes against threads: one iteration, double link, N = {num} "
        f"(seconds, the median of {repeats} rounds in which the configurations alternate; "
        "the same 2 sample shards in every row)\n"
    )
    configs = [("P = 2 processes × 1 thread", 2, 1), ("1 process × 2 threads", 1, 2)]
    configs.append(("1 process × 1 thread", 1, 1))
    runs: dict[str, list[dict | None]] = {name: [] for name, _, _ in configs}
    for _ in range(max(1, repeats)):
        for name, p, t in configs:
            runs[name].append(_distributed_point(num, p, t))
    points = {name: _median_point(point_runs) for name, point_runs in runs.items()}
    two, threaded, single = (points[name] for name, _, _ in configs)
    rows = []
    for name, point in points.items():
        if point is None:
            rows.append([name, "failed", "", "", "", ""])
            continue
        rows.append(
            [name]
            + [f"{point[k]:.2f}" for k in ("rollout", "dual", "fit", "total")]
            + [f"{point['kl_error']:.0e} / {point['feature_error']:.0e}"]
        )
    _table(["configuration", "rollout", "dual", "fit", "total", "\\|KL−ε\\| / feature error"], rows)
    if two is None or threaded is None or single is None:
        return
    print(
        "totals of the rounds: "
        + "; ".join(
            f"{name}: {', '.join(f'{t:.2f}' for t in points[name]['totals'])}" for name in points
        )
    )
    diff = max(
        float(torch.tensor(a).sub(torch.tensor(b)).abs().max() / torch.tensor(b).abs().max())
        for key in single["policy"]
        for a, b in [(two["policy"][key], single["policy"][key])]
    )
    print(
        f"speed-up of P = 2 over 1 process × 2 threads: {threaded['total'] / two['total']:.2f}×; "
        f"parallel efficiency against 1 thread, t₁ / (2 · t₂): "
        f"{100 * single['total'] / (2 * two['total']):.0f}% "
        f"(dual {100 * single['dual'] / (2 * two['dual']):.0f}%, rollout "
        f"{100 * single['rollout'] / (2 * two['rollout']):.0f}%); updated policy, P = 2 against "
        f"1 process: largest difference {diff:.1e} of the largest entry"
    )
    # P = 2 is s× faster than 2 threads exactly when its efficiency is s · t₁ / (2 · t_2thr):
    # the better the threads scale, the less processes can gain over them.
    print(
        f"a second thread gave {single['total'] / threaded['total']:.2f}× here, so P = 2 at "
        f"100% efficiency would be {2 * threaded['total'] / single['total']:.2f}× faster than "
        "2 threads"
    )
    comm, dual = two["update_comm"], two["dual_comm"]
    if not dual:
        print("(PIREPS.update did not call PIREPS.weights: no count of the dual alone)\n")
        return
    newton = max(two["newton"], 1.0)
    dual_calls = sum(dual["calls"].values())
    print(
        f"all-reduces of one iteration at P = 2: {sum(comm['calls'].values())} calls "
        f"({comm['calls']}), {comm['bytes'] / 1e3:.1f} kB per process; the dual alone "
        f"{dual_calls} calls, {dual['bytes'] / 1e3:.1f} kB over {two['newton']:.0f} Newton "
        f"iterations (the most of any step): {dual_calls / newton:.1f} calls and "
        f"{dual['bytes'] / newton / 1e3:.1f} kB per Newton iteration\n",
        flush=True,
    )


# ----------------------------------------------------------------------------- main


def main() -> None:
    if ARGS.child is not None and ARGS.child.startswith("distributed:"):
        _distributed_child(ARGS.child)
        return
    if ARGS.child is not None:
        _child(ARGS.child)
        return
    if ARGS.machine_child is not None:
        _machine_child(ARGS.machine_child)
        return
    if ARGS.sampler_child is not None:
        _sampler_child(ARGS.sampler_child)
        return
    sections = [s for s in ARGS.sections.split(",") if s]
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise SystemExit(f"unknown sections {sorted(unknown)}; choose from {SECTIONS}")
    compiled = not ARGS.no_compile
    print(
        f"pireps_torch benchmark: {_machine()}, device {ARGS.device}"
        + (", cold inductor cache" if ARGS.cold_compile else "")
        + "\n",
        flush=True,
    )
    start = time.perf_counter()
    if "rollout" in sections:
        bench_rollouts(ARGS.device, ARGS.repeats, ARGS.quick, compiled)
    if "dual" in sections:
        bench_dual(ARGS.device, ARGS.repeats, ARGS.quick)
    if "iteration" in sections:
        bench_iteration(ARGS.device, ARGS.repeats, compiled)
    if "train" in sections and not ARGS.quick:
        threads = [int(v) for v in ARGS.train_threads.split(",")]
        bench_train(ARGS.device, compiled, ARGS.baseline, threads)
    if "sampler" in sections and ARGS.device == "cpu":
        bench_sampler()
    if "mujoco" in sections:
        bench_mujoco(ARGS.repeats, ARGS.quick)
    if "rbd" in sections:
        bench_rbd(ARGS.device, ARGS.repeats, ARGS.quick, compiled)
    if "scaling" in sections:
        samples = [int(s) for s in ARGS.scaling_samples.split(",")]
        bench_scaling(ARGS.device, [s for s in samples if s <= 10_000] if ARGS.quick else samples)
    if "machine" in sections:
        samples = [int(s) for s in ARGS.machine_samples.split(",")]
        bench_machine(
            ARGS.machine_iterations, [s for s in samples if s <= 800] if ARGS.quick else samples
        )
    if "crossover" in sections and not ARGS.quick:
        bench_crossover([int(s) for s in ARGS.crossover_samples.split(",")])
    if "distributed" in sections:
        bench_distributed(ARGS.distributed_samples, ARGS.distributed_repeats)
    if "helpers" in sections and ARGS.device == "cpu":
        samples = [int(s) for s in ARGS.helpers_samples.split(",")]
        bench_helpers([s for s in samples if s <= 800] if ARGS.quick else samples, ARGS.repeats)
    print(f"suite: {time.perf_counter() - start:.0f} s; {_machine()}")


if __name__ == "__main__":
    main()
