"""Per-seed table of a beyond-the-paper sweep (docs/beyond.md), read from each job's metrics.json.

    python tools/beyond_table.py SWEEP_DIR [SWEEP_DIR ...]

One row per job: algorithm, seed, N, iterations, final balance error and success rate of the
1000 evaluation rollouts, the first evaluated iteration with success ≥ 90% and ≥ 98%, and the
run's wall time; then the mean of each algorithm's rows. Markdown on stdout.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def first_iteration(history: list[dict], level: float) -> int | None:
    """The first evaluated iteration whose success rate is at least ``level``."""
    for row in history:
        if row.get("eval/success_rate", -1.0) >= level:
            return int(row["iteration"])
    return None


def job_row(job: Path) -> dict:
    metrics = json.loads((job / "metrics.json").read_text())
    config, final = metrics["config"], metrics["final"]
    gamma, pooling = (config["algorithm"].get(k) for k in ("entropy_loss_bound", "time_pooling"))
    paper = gamma is None and not pooling
    return {
        "algorithm": "paper-faithful" if paper else f"γ={gamma}, h={pooling or 0}",
        "seed": config["seed"],
        "N": config["algorithm"]["num_samples"],
        "iterations": metrics["iteration"],
        "noise_std": config["task"].get("noise_std"),
        "error": final["eval/balance_error"],
        "success": final["eval/success_rate"],
        "to90": first_iteration(metrics["history"], 0.9),
        "to98": first_iteration(metrics["history"], 0.98),
        "wall_s": metrics.get("wall_time_s", float("nan")),
        "status": metrics["status"],
    }


def _or_dash(value: int | None) -> str:
    return "–" if value is None else str(value)


def table(rows: list[dict]) -> str:
    head = "| algorithm | σ_w | seed | N | its | balance error (rad) | success | first ≥90% | first ≥98% | wall (s) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            f"| {r['algorithm']} | {r['noise_std']:.3g} | {r['seed']} | {r['N']} | {r['iterations']} "
            f"| {r['error']:.4f} | {r['success']:.3f} | {_or_dash(r['to90'])} | {_or_dash(r['to98'])} "
            f"| {r['wall_s']:.0f} |" + ("" if r["status"] == "completed" else f" {r['status']}")
        )
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["algorithm"], r["noise_std"], r["N"], r["iterations"])].append(r)
    for (name, *_), rs in groups.items():
        error, success, wall = (
            sum(r[k] for r in rs) / len(rs) for k in ("error", "success", "wall_s")
        )
        lines.append(
            f"| **{name}, mean of {len(rs)}** | | | | | **{error:.4f}** | **{success:.3f}** "
            f"| | | {wall:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep_dirs", type=Path, nargs="+")
    args = parser.parse_args(argv)
    rows = [job_row(j.parent) for d in args.sweep_dirs for j in sorted(d.glob("*/metrics.json"))]
    rows.sort(key=lambda r: (r["noise_std"], r["algorithm"], r["seed"]))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
