"""Train the cart-pole swing-up from plain Python, then run the learned controller.

    python examples/cartpole/train.py                                   # 60 iterations, N = 400
    python examples/cartpole/train.py --iterations 3 --num-samples 40 --output-dir /tmp/cartpole

Writes the run (TensorBoard events, metrics.json, checkpoint.pt) to ``--output-dir``, prints
the final evaluation (the task's own figures: ``upright_error``, ``success_rate``,
``cart_offset``), reloads the policy from the checkpoint and swings the pole up once.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch
from cartpole import CartPoleTask  # this folder is on sys.path when the file runs as a script

import pireps_torch as pt

# The settings the cart-pole learns with (examples/cartpole/README.md): a wide initial
# exploration, because swinging the pole up takes forces near the limit.
INIT_STD = 10.0
KL_BOUND = 0.9


def train_cartpole(
    *,
    output_dir: str | Path,
    iterations: int = 60,
    num_samples: int = 400,
    seed: int = 0,
    eval_every: int = 10,
    eval_samples: int = 1000,
) -> dict[str, Any]:
    """Train a time-varying linear-Gaussian policy on `CartPoleTask` with PI-REPS.

    Returns:
        The run's summary; ``summary["final"]`` holds the last evaluation's ``eval/…`` figures.
    """
    task = CartPoleTask()
    policy = pt.LinearGaussianPolicy.for_task(task, init_std=INIT_STD)
    algorithm = pt.PIREPS(num_samples=num_samples, kl_bound=KL_BOUND)
    return pt.train(
        task,
        policy,
        algorithm,
        iterations=iterations,
        output_dir=output_dir,
        seed=seed,
        eval_every=eval_every,
        eval_samples=eval_samples,
    )


def swing_up(output_dir: str | Path, seed: int = 0) -> torch.Tensor:
    """Reload the trained policy and run it once, under the control noise; the states (T+1, 4)."""
    task, policy = CartPoleTask(), pt.load_policy(output_dir)
    generator = torch.Generator().manual_seed(seed)
    x = task.initial_state(1, generator)
    states = [x]
    noise_std = task.noise_cov.diagonal().sqrt()
    for t in range(task.horizon):
        u = policy.act(t, x)  # the command; the dynamics saturates u + ε (task.saturate)
        noise = torch.randn(u.shape, generator=generator, dtype=u.dtype) * noise_std
        x = task.dynamics.step(t, x, u + noise)
        states.append(x)
    return torch.cat(states)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", type=Path, default=Path("runs/cartpole"))
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--num-samples", type=int, default=400, help="N rollouts per iteration")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=10)
    parser.add_argument("--eval-samples", type=int, default=1000)
    args = parser.parse_args(argv)
    summary = train_cartpole(
        output_dir=args.output_dir,
        iterations=args.iterations,
        num_samples=args.num_samples,
        seed=args.seed,
        eval_every=args.eval_every,
        eval_samples=args.eval_samples,
    )
    print(f"{summary['status']}: {args.iterations} iterations in {summary['wall_time_s']:.1f} s")
    for key, value in summary["final"].items():
        if not key.startswith("eval/time"):
            print(f"  {key}: {value:.4g}")
    p, theta = swing_up(args.output_dir)[-1].tolist()[:2]
    print(f"one swing-up of the reloaded policy ends at cart {p:+.3f} m, pole {theta:+.3f} rad")
    return 0 if summary["status"] == "completed" else 1


if __name__ == "__main__":
    sys.exit(main())
