"""The three policy families side by side on the paper's double-link job, several seeds.

    OMP_NUM_THREADS=1 python tools/policy_comparison.py [--seeds 0 1 2]
        [--policies linear_gaussian mlp mixture] [--out comparison.json] [overrides ...]

Each run is exactly ``pireps-train algorithm=pireps_paper iterations=100 eval_every=10
policy=<name> seed=<s> [overrides]`` (the same Hydra config, built by `pireps_torch.cli.build`,
trained by `Trainer`; outputs under a temporary directory): double-link swing-up, the paper's
step-based PI-REPS, N = 800, 100 iterations, evaluation on
1000 noisy rollouts of the deterministic controller every 10 iterations (docs/algorithm.md §5).
Prints a markdown table: final balance error and success rate, the first evaluated
iteration that meets the targets (balance error ≤ 0.15 rad and success ≥ 80%), wall time and
the mean seconds per fit.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import torch
from hydra import compose, initialize_config_module

from pireps_torch.cli import build
from pireps_torch.trainer import Trainer

BALANCE_TARGET, SUCCESS_TARGET = 0.15, 0.80
# The job the comparison was measured on (docs/policies.md): the paper's algorithm, not the
# default job's pooling schedule; overrides given on the command line come after it.
PAPER_JOB = ["algorithm=pireps_paper", "iterations=100", "eval_every=10", "progress=false"]


def run_one(policy: str, seed: int, overrides: list[str], root: Path) -> dict:
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = compose(
            config_name="config", overrides=[f"policy={policy}", f"seed={seed}", *overrides]
        )
    parts = build(cfg)
    trainer = Trainer(
        **parts,
        output_dir=root / f"{policy}-{seed}",
        iterations=cfg.iterations,
        eval_every=cfg.eval_every,
        eval_samples=cfg.eval_samples,
        checkpoint_every=cfg.checkpoint_every,
        seed=cfg.seed,
    )
    fit_times: list[float] = []
    evals: list[tuple[int, float, float]] = []

    def record(iteration: int, metrics: dict[str, float]) -> None:
        fit_times.append(metrics["time/fit"])
        if "eval/balance_error" in metrics:
            evals.append((iteration, metrics["eval/balance_error"], metrics["eval/success_rate"]))

    summary = trainer.run(callback=record)
    reached = next((i for i, b, s in evals if b <= BALANCE_TARGET and s >= SUCCESS_TARGET), None)
    final = summary["final"]
    return {
        "policy": policy,
        "seed": seed,
        "iterations": cfg.iterations,
        "first_at_target": reached,
        "balance_error": final["eval/balance_error"],
        "success_rate": final["eval/success_rate"],
        "return": final["eval/return"],
        "wall_time_s": summary["wall_time_s"],
        "fit_s_per_iteration": statistics.mean(fit_times),
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| policy | seed | iterations | first at target | balance error (rad) | success | wall time | fit s/iteration |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['seed']} | {r['iterations']} | {r['first_at_target'] or '–'} | "
            f"{r['balance_error']:.3f} | {r['success_rate']:.1%} | {r['wall_time_s']:.0f} s | {r['fit_s_per_iteration']:.3f} |"
        )
    for policy in dict.fromkeys(r["policy"] for r in rows):
        group = [r for r in rows if r["policy"] == policy]

        def mean(key: str, group: list[dict] = group) -> float:
            return statistics.mean(r[key] for r in group)

        met = sum(
            r["balance_error"] <= BALANCE_TARGET and r["success_rate"] >= SUCCESS_TARGET
            for r in group
        )
        lines.append(
            f"| **{policy}** | mean of {len(group)} | | {met}/{len(group)} meet the targets | "
            f"{mean('balance_error'):.3f} | {mean('success_rate'):.1%} | {mean('wall_time_s'):.0f} s | "
            f"{mean('fit_s_per_iteration'):.3f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--policies", nargs="+", default=["linear_gaussian", "mlp", "mixture"])
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON")
    parser.add_argument(
        "overrides", nargs="*", help="Hydra overrides for every run, e.g. iterations=150"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for policy in args.policies:
            for seed in args.seeds:
                rows.append(run_one(policy, seed, [*PAPER_JOB, *args.overrides], Path(tmp)))
                print(json.dumps(rows[-1]), flush=True)
    print(table(rows))
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
