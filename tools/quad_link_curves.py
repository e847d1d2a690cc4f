"""Learning curves (balance error and success rate of the evaluations) of training runs.

    python tools/quad_link_curves.py --out docs/figures/quad_link \
        --run "iLQR init, seed 0=outputs/ql_s0" --run "iLQR init, seed 1=outputs/ql_s1" ...

Each ``--run LABEL=RUN_DIR`` reads RUN_DIR/metrics.json (its ``history``: the rows with
``eval/balance_error``); writes OUT.png and prints each run's evaluations. ``--bar
ERROR,SUCCESS`` draws a reference (default: 0.132 rad, 78%).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def curve(run: Path) -> tuple[list[int], list[float], list[float]]:
    """Iterations, balance errors and success rates of a run's evaluations."""
    history = json.loads((run / "metrics.json").read_text())["history"]
    rows = [r for r in history if "eval/balance_error" in r]
    return (
        [r["iteration"] for r in rows],
        [r["eval/balance_error"] for r in rows],
        [r["eval/success_rate"] for r in rows],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, help="LABEL=RUN_DIR")
    parser.add_argument("--out", required=True, help="output prefix (OUT.png)")
    parser.add_argument("--bar", default="0.132,0.78", help="reference ERROR,SUCCESS")
    parser.add_argument("--title", default="quad-link swing-up, N = 800")
    args = parser.parse_args()
    bar_error, bar_success = (float(v) for v in args.bar.split(","))
    fig = Figure(figsize=(10, 4))
    FigureCanvasAgg(fig)
    ax_err, ax_succ = fig.subplots(1, 2)
    for spec in args.run:
        label, _, path = spec.rpartition("=")  # a label may hold "="
        its, err, succ = curve(Path(path))
        style = "--" if "paper" in label.lower() and "ilqr" not in label.lower() else "-"
        ax_err.plot(its, err, style, label=label)
        ax_succ.plot(its, [100 * s for s in succ], style, label=label)
        print(
            label,
            [(i, round(e, 4), round(100 * s, 1)) for i, e, s in zip(its, err, succ, strict=True)],
        )
    ax_err.axhline(bar_error, color="k", lw=0.8, ls=":", label=f"bar {bar_error} rad")
    ax_succ.axhline(100 * bar_success, color="k", lw=0.8, ls=":", label=f"bar {bar_success:.0%}")
    ax_err.set(xlabel="iteration", ylabel="balance error (rad)", yscale="log", title=args.title)
    ax_succ.set(xlabel="iteration", ylabel="success rate (%)", ylim=(0, 100))
    ax_err.legend(fontsize=7)
    ax_succ.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(f"{args.out}.png", dpi=110)


if __name__ == "__main__":
    main()
