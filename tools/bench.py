"""Benchmarks: rollout throughput and the seconds per phase of one PI-REPS iteration.

    python tools/bench.py [--device cpu|cuda] [--dtype float64|float32] [--repeats 3]

Prints simulated control steps per second (and integrator substeps per second) for the
double and quad link at N = 800, T = 70, and rollout / dual / fit seconds of one step-based
PI-REPS iteration on the double link. Timings take the median of ``--repeats`` runs after
one warm-up run.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from pireps_torch.algorithms import PIREPS
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import SwingUpTask


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _timed(fn, repeats: int, device: str) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _setup(num_links: int, device: str, dtype: str):
    task = SwingUpTask(num_links=num_links, torque_limit=10.0 * num_links / 2, device=device, dtype=dtype)
    policy = LinearGaussianPolicy(
        horizon=task.horizon, state_dim=task.state_dim, action_dim=task.action_dim,
        device=device, dtype=dtype,
    )
    return task, policy


def bench_rollouts(num_samples: int, repeats: int, device: str, dtype: str) -> None:
    print(f"\nrollout throughput (N = {num_samples}, T = 70, semi-implicit Euler, 10 substeps)")
    print(f"{'task':<12}{'seconds':>10}{'control steps/s':>18}{'substeps/s':>14}")
    for name, links in (("double link", 2), ("quad link", 4)):
        task, policy = _setup(links, device, dtype)
        gen = torch.Generator(device=device).manual_seed(0)
        seconds = _timed(lambda: rollout(task, policy, num_samples, generator=gen), repeats, device)
        steps = num_samples * task.horizon
        print(f"{name:<12}{seconds:>10.4f}{steps / seconds:>18,.0f}{steps * 10 / seconds:>14,.0f}")


def bench_iteration(num_samples: int, repeats: int, device: str, dtype: str) -> None:
    print(f"\none step-based PI-REPS iteration, double link, N = {num_samples} (seconds per phase)")
    task, policy = _setup(2, device, dtype)
    algorithm = PIREPS(num_samples=num_samples)
    gen = torch.Generator(device=device).manual_seed(0)
    state = algorithm.init_state()
    # Train a few iterations first so the duals look like mid-training ones.
    for _ in range(5):
        state, _ = algorithm.update(task, policy, rollout(task, policy, num_samples, generator=gen), state)
    phases: dict[str, list[float]] = {"rollout": [], "dual": [], "fit": [], "total": []}
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        traj = rollout(task, policy, num_samples, generator=gen)
        _sync(device)
        rolled = time.perf_counter()
        state, metrics = algorithm.update(task, policy, traj, state)
        _sync(device)
        phases["rollout"].append(rolled - start)
        phases["dual"].append(metrics["time/dual"])
        phases["fit"].append(metrics["time/fit"])
        phases["total"].append(time.perf_counter() - start)
    for name, values in phases.items():
        print(f"  {name:<8}{statistics.median(values):>10.4f} s")
    print(f"  dual: worst |KL - eps| {metrics['dual/kl_error_max']:.1e}, "
          f"worst feature error {metrics['dual/feature_error_max']:.1e}, "
          f"max Newton iterations {metrics['dual/iterations_max']:.0f}, fallbacks {metrics['dual/fallbacks']:.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    parser.add_argument("--samples", type=int, default=800)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"pireps_torch benchmark: torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"{torch.get_num_threads()} threads, device {args.device}, {args.dtype}")
    bench_rollouts(args.samples, args.repeats, args.device, args.dtype)
    bench_iteration(args.samples, args.repeats, args.device, args.dtype)


if __name__ == "__main__":
    main()
