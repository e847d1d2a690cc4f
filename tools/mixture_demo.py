"""Two equally good solutions: where a mixture policy keeps both and a single Gaussian does not.

    OMP_NUM_THREADS=1 python tools/mixture_demo.py [--iterations 60] [--seed 0]
        [--out docs/figures/mixture_demo.png]

Runs step-based PI-REPS (N = 800, ε = 0.9) on `ObstacleTask` (a point mass passes a disk on
the left or on the right; the task is mirror symmetric, so p* has two equal modes) with the
linear-Gaussian, the MLP and the 2-component mixture policy, all from the same seed. After
every iteration it records, of the N sampled rollouts, the share passing left / right and
the collision rate; at the end it evaluates the deterministic controller (1000 noisy
rollouts) and plots sampled trajectories of each policy with the learning curves.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from pireps_torch.algorithms import PIREPS
from pireps_torch.evaluation import evaluate
from pireps_torch.policies import LinearGaussianPolicy, MixturePolicy, MLPPolicy
from pireps_torch.rollout import Trajectories, rollout
from pireps_torch.tasks import ObstacleTask

POLICIES = {
    "linear-Gaussian": lambda dims, seed: LinearGaussianPolicy(**dims),
    "MLP": lambda dims, seed: MLPPolicy(**dims, seed=seed),
    # The controller commits to the most probable expert: on this task the modes must not be averaged.
    "mixture (K=2)": lambda dims, seed: MixturePolicy(
        **dims, num_components=2, deterministic_action="expert", seed=seed
    ),
}


def train(name: str, task: ObstacleTask, iterations: int, seed: int) -> dict:
    """PI-REPS on the task; the sample statistics of every iteration and the final policy."""
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    policy = POLICIES[name](dims, seed)
    algorithm = PIREPS(num_samples=800, kl_bound=0.9)
    state, generator = algorithm.init_state(), torch.Generator().manual_seed(seed)
    history, start = [], time.perf_counter()
    for _ in range(iterations):
        trajectories = rollout(task, policy, algorithm.num_samples, generator=generator)
        history.append(
            {**task.metrics(trajectories), "return": float(trajectories.returns().mean())}
        )
        state, _ = algorithm.update(task, policy, trajectories, state)
    wall = time.perf_counter() - start
    final_samples = rollout(task, policy, 1000, generator=generator)
    eval_gen = torch.Generator().manual_seed(seed + 1_000_003)
    return {
        "policy": policy,
        "history": history,
        "wall_time_s": wall,
        "samples": final_samples,
        "sample_metrics": task.metrics(final_samples),
        "controller": evaluate(task, policy, 1000, generator=eval_gen),
    }


def two_plans(
    task: ObstacleTask,
    num_samples: int,
    generator: torch.Generator,
    detour: float = 0.8,
    std: float = 0.2,
) -> Trajectories:
    """Rollouts of two equally good open-loop plans, half around each side of the disk.

    Plan ±: p_x(t) = ±(detour/2)(1 − cos 2πt/T), p_y(t) = (g/2)(1 − cos πt/T), at rest at both
    ends; the commands are their accelerations plus exploration N(0, std² I).
    """
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    seconds = task.horizon * task.dynamics.dt
    time = torch.arange(task.horizon, dtype=torch.float64) * task.dynamics.dt
    lateral = (
        0.5 * detour * (2 * torch.pi / seconds) ** 2 * torch.cos(2 * torch.pi * time / seconds)
    )
    forward = (
        0.5 * float(task.goal[1]) * (torch.pi / seconds) ** 2 * torch.cos(torch.pi * time / seconds)
    )
    batches = []
    for sign in (-1.0, 1.0):
        plan = LinearGaussianPolicy(**dims, init_std=std)
        plan.offset.copy_(torch.stack([sign * lateral, forward], -1))
        batches.append(rollout(task, plan, num_samples // 2, generator=generator))
    return Trajectories(
        *(
            torch.cat([getattr(b, f) for b in batches], dim=1)
            for f in Trajectories.__dataclass_fields__
        )
    )


def one_fit(task: ObstacleTask, seed: int, num_samples: int = 4000) -> dict:
    """Every family fitted once, with equal weights, to rollouts of the two plans: the weighted ML
    step of docs/algorithm.md §2 on a bimodal target. Each fitted policy is then sampled."""
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    generator = torch.Generator().manual_seed(seed)
    batch = two_plans(task, num_samples, generator)
    weights = torch.full(batch.log_ratio.shape, 1.0 / num_samples, dtype=batch.states.dtype)
    out = {"plans": {"samples": batch, "sample_metrics": task.metrics(batch)}}
    for name, build_policy in POLICIES.items():
        policy = build_policy(dims, seed)
        for _ in range(1 if name != "MLP" else 20):  # the MLP's Adam fit: more epochs from scratch
            policy.fit(batch.states[:-1], batch.controls, weights, task.noise_cov)
        samples = rollout(task, policy, 1000, generator=generator)
        out[name] = {"samples": samples, "sample_metrics": task.metrics(samples)}
    return out


def _paths(ax, task: ObstacleTask, states: torch.Tensor, title: str) -> None:
    import matplotlib.pyplot as plt

    states = states[:, :150]  # (T+1, 150, 4)
    sides = task.sides(states)
    for i in range(states.shape[1]):
        color = "tab:blue" if sides[i] < 0 else "tab:orange"
        ax.plot(states[:, i, 0], states[:, i, 1], color=color, alpha=0.25, lw=0.8)
    ax.add_patch(
        plt.Circle(tuple(task.obstacle.tolist()), task.obstacle_radius, color="0.3", alpha=0.6)
    )
    ax.plot(*task.goal.tolist(), marker="*", ms=14, color="tab:green")
    ax.plot(0, 0, marker="o", color="k")
    ax.set_title(title, fontsize=9)
    ax.set_xlim(-1.8, 1.8)
    ax.set_ylim(-0.4, 2.6)
    ax.set_aspect("equal")
    ax.set_xlabel("p_x (m)")


def plot(task: ObstacleTask, fits: dict[str, dict], results: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(3, len(names), figsize=(4.2 * len(names), 12.6), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        sm = fits[name]["sample_metrics"]
        _paths(
            ax,
            task,
            fits[name]["samples"].states,
            f"{name}: ML fit to the two plans' rollouts\nsamples: left {sm['left_share']:.0%} / right "
            f"{sm['right_share']:.0%}, hit {sm['collision_rate']:.0%}",
        )
    for ax, name in zip(axes[1], names, strict=True):
        sm, cm = results[name]["sample_metrics"], results[name]["controller"]
        _paths(
            ax,
            task,
            results[name]["samples"].states,
            f"{name}: after {len(results[name]['history'])} PI-REPS iterations\nsamples: left "
            f"{sm['left_share']:.0%} / right {sm['right_share']:.0%}, hit {sm['collision_rate']:.0%}; "
            f"controller: success {cm['success_rate']:.0%}",
        )
    axes[0, 0].set_ylabel("p_y (m)")
    axes[1, 0].set_ylabel("p_y (m)")
    keys = [
        ("left_share", "share of sampled rollouts passing left"),
        ("collision_rate", "share of sampled rollouts hitting the disk"),
        ("return", "mean return of the samples"),
    ]
    for ax, (key, label) in zip(
        axes[2], keys, strict=False
    ):  # one panel per key, up to the columns
        for name in names:
            ax.plot([h[key] for h in results[name]["history"]], label=name)
        ax.set_xlabel("PI-REPS iteration")
        ax.set_title(label, fontsize=9)
        if key == "return":
            ax.set_yscale("symlog")
    axes[2, 0].axhline(0.5, color="0.6", ls="--", lw=0.8)
    axes[2, 0].set_ylim(-0.05, 1.05)
    axes[2, 0].legend(fontsize=8)
    fig.suptitle("ObstacleTask: two equally good ways around the disk (blue: left, orange: right)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/mixture_demo.png"))
    parser.add_argument("--policies", nargs="*", default=list(POLICIES))
    args = parser.parse_args()
    torch.set_num_threads(1)
    task = ObstacleTask()
    fits = one_fit(task, args.seed)
    for name, f in fits.items():
        print(
            f"one weighted fit, {name}: "
            + ", ".join(f"{k} {v:.3f}" for k, v in f["sample_metrics"].items())
        )
    results = {name: train(name, task, args.iterations, args.seed) for name in args.policies}
    rows = []
    for name, r in results.items():
        rows.append(
            {
                "policy": name,
                "wall_time_s": round(r["wall_time_s"], 1),
                **{f"samples/{k}": round(v, 3) for k, v in r["sample_metrics"].items()},
                **{f"controller/{k}": round(v, 3) for k, v in r["controller"].items()},
            }
        )
    print(
        "| policy | samples left / right | samples hitting | controller success | controller hitting | controller return | wall |"
    )
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['policy']} | {row['samples/left_share']:.0%} / {row['samples/right_share']:.0%} | "
            f"{row['samples/collision_rate']:.1%} | {row['controller/success_rate']:.1%} | "
            f"{row['controller/collision_rate']:.1%} | {row['controller/return']:.1f} | {row['wall_time_s']} s |"
        )
    print(json.dumps(rows, indent=1))
    plot(task, fits, results, args.out)
    print(f"plot: {args.out}")


if __name__ == "__main__":
    main()
