"""Draw one figure panel of the paper from a sweep: mean ± standard error across seeds.

    python tools/plot_experiment.py SWEEP_DIR [SWEEP_DIR ...] [--x iteration|samples|both]
        [--out PREFIX] [--metrics eval/return,eval/success_rate,...] [--log-x]
        [--samples-label "real episodes"] [--where KEY=VALUE ...]

SWEEP_DIR is a Hydra multirun directory (``multirun/<figure>/<date_time>``, one folder per
job). Each job's scalars are read from its TensorBoard events (``tb/``), or from its
``metrics.json`` where there are none; its swept values from ``.hydra/overrides.yaml``. Jobs
that differ only in ``seed`` form one curve. Writes ``PREFIX.png``, ``PREFIX.pdf`` and
``PREFIX.md`` (a table per curve: the final return and the task's own evaluation figures,
mean ± s.e., the iterations each seed needed to reach a success rate of 50% where the task
reports ``success_rate``, and the jobs whose metrics.json does not say "completed", e.g. a
diverged run), by default
``SWEEP_DIR/plot.*``, and prints the table. Several sweeps are drawn in one panel (e.g.
model-based beside model-free PI-REPS, against real episodes: ``--x samples``).

The figures are the ``eval/…`` tags the jobs logged: the return and whatever the task's
``metrics`` reports (``balance_error`` and ``success_rate`` for the swing-up,
``upright_error``, ``success_rate`` and ``cart_offset`` for the cart-pole example);
``--metrics`` picks others (e.g. ``eval/pi_objective``, ``train/return``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

RETURN_TAG = "eval/return"
# Logged by every evaluation, but not drawn unless asked for (--metrics).
NOT_DRAWN = ("eval/pi_objective",)
SUCCESS_TAG = "eval/success_rate"
SUCCESS_LEVEL = 0.5  # "iterations to success": first evaluation with this success rate
LABELS = {  # the paper's names for the methods
    "pireps": "PI-REPS",
    "pireps_paper": "PI-REPS",
    "pireps_no_features": "No features",
    "pireps_episode": "PI-REPS episode-based",
    "pi2_feedback": "PI² feedback",
    "pi2_open_loop": "PI² open loop",
    "step_n400": "step-based, N=400",
    "episode_n400": "episode-based, N=400",
    "episode_n2000": "episode-based, N=2000",
    "pireps_pooled": "PI-REPS + time pooling",
    "pireps_beyond": "PI-REPS + pooling + entropy bound",
    "pireps_entropy": "PI-REPS + entropy bound",
    "quick/fig4b": "model-based, MLP ensemble",
    "quick/fig4b_linear": "model-based, linear",
    "fig4b_linear": "model-based, linear",
    "fig4b": "model-based, MLP ensemble",
    "quick/fig1a": "model-free",
    "fig1a": "model-free",
}
KEYS = {
    "+experiment": "",
    "+experiment/method": "",
    "+experiment/curve": "",
    "algorithm": "",
    "algorithm.num_samples": "N=",
    "algorithm.kl_bound": "ε=",
    "policy.init_std": "Σ₀ std=",
    "task.noise_std": "σ_w=",
    "algorithm/model": "model=",
    "algorithm.pireps.num_samples": "virtual N=",
    "algorithm.pireps.kl_bound": "ε=",
    "algorithm.model.time_bandwidth": "kernel ±",
    "algorithm.model.forgetting": "γ=",
    "algorithm.model.noise_scale": "model noise=",
    "algorithm.model.members": "members=",
    "algorithm.model.angle_dims": "angle dims=",
    "algorithm.updates_per_fit": "updates per fit=",
    # the model-based keys of sweeps run before they moved under algorithm.model/pireps
    "algorithm.time_bandwidth": "kernel ±",
    "algorithm.forgetting": "γ=",
    "algorithm.virtual_updates": "updates per fit=",
    "algorithm.virtual_samples": "virtual N=",
    "algorithm.model_noise_scale": "model noise=",
    "algorithm.ensemble_members": "members=",
    "algorithm.angle_dims": "angle dims=",
}
TITLES = {
    "eval/return": "return (mean policy)",
    "eval/balance_error": "balance error (rad)",
    "eval/success_rate": "success rate",
    "eval/pi_objective": "PI objective J",
    "train/return": "return (samples)",
}


@dataclass
class Run:
    """One job of the sweep: its swept values and its scalar series."""

    path: Path
    overrides: dict[str, str]
    series: dict[str, dict[int, float]] = field(default_factory=dict)  # tag → {iteration: value}
    status: str = "unknown"  # metrics.json's: completed, failed, interrupted, running

    @property
    def seed(self) -> str:
        return self.overrides.get("seed", "0")


def read_overrides(job: Path) -> dict[str, str]:
    """``key=value`` overrides of a job (Hydra's ``.hydra/overrides.yaml``), else from metrics.json."""
    path = job / ".hydra" / "overrides.yaml"
    if path.is_file():
        items = yaml.safe_load(path.read_text()) or []
        return dict(item.split("=", 1) for item in items if "=" in item)
    metrics = job / "metrics.json"
    if metrics.is_file():
        return {"seed": str(json.loads(metrics.read_text()).get("config", {}).get("seed", 0))}
    return {}


def read_tensorboard(tb_dir: Path) -> dict[str, dict[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}


def read_metrics_json(path: Path) -> dict[str, dict[int, float]]:
    series: dict[str, dict[int, float]] = defaultdict(dict)
    for row in json.loads(path.read_text()).get("history", []):
        step = int(row["iteration"])
        for tag, value in row.items():
            if tag != "iteration" and isinstance(value, (int, float)):
                series[tag][step] = float(value)
    return dict(series)


def load_sweep(sweep_dir: Path) -> list[Run]:
    """Every job folder of the sweep that has TensorBoard events or a metrics.json."""
    runs = []
    for job in sorted(p for p in sweep_dir.iterdir() if p.is_dir()):
        tb, metrics = job / "tb", job / "metrics.json"
        if tb.is_dir() and any(tb.iterdir()):
            series = read_tensorboard(tb)
        elif metrics.is_file():
            series = read_metrics_json(metrics)
        else:
            continue
        status = (
            json.loads(metrics.read_text()).get("status", "unknown")
            if metrics.is_file()
            else "running"
        )
        runs.append(Run(job, read_overrides(job), series, status))
    if not runs:
        raise FileNotFoundError(f"{sweep_dir} holds no job folders with tb/ or metrics.json")
    return runs


def curve_label(key: tuple[tuple[str, str], ...]) -> str:
    parts = []
    for name, value in key:
        if value == "":  # a key other sweeps set and this one leaves at its default
            continue
        value = LABELS.get(value, value)
        if name == "policy.init_std" and float(value) <= 1e-3:
            parts.append("noise only")
        elif name == "task.noise_std":
            parts.append(f"σ_w={float(value):.3g}")
        else:
            parts.append(f"{KEYS.get(name, name + '=')}{value}")
    return ", ".join(parts) or "all runs"


def group_runs(runs: list[Run]) -> dict[tuple[tuple[str, str], ...], list[Run]]:
    """Curves: runs that differ only in ``seed``, keyed by the overrides that vary across runs."""
    names = sorted({k for r in runs for k in r.overrides if k != "seed"})
    varying = [k for k in names if len({r.overrides.get(k) for r in runs}) > 1]
    groups: dict[tuple[tuple[str, str], ...], list[Run]] = defaultdict(list)
    for run in runs:
        groups[tuple((k, run.overrides.get(k, "")) for k in varying)].append(run)
    return dict(sorted(groups.items(), key=lambda kv: _sort_key(kv[0])))


def _sort_key(key):
    out = []
    for _name, value in key:
        try:
            out.append((0, float(value), ""))
        except ValueError:
            order = list(LABELS).index(value) if value in LABELS else len(LABELS)
            out.append((1, order, value))
    return out


def mean_and_se(runs: list[Run], tag: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Iterations every run has ``tag`` at, the mean across runs and the standard error."""
    steps = sorted(set.intersection(*(set(r.series.get(tag, {})) for r in runs)))
    values = np.array(
        [[r.series[tag][s] for s in steps] for r in runs], dtype=float
    )  # (seeds, steps)
    mean = values.mean(axis=0) if steps else np.array([])
    se = (
        values.std(axis=0, ddof=1) / math.sqrt(len(runs))
        if len(runs) > 1 and steps
        else np.zeros_like(mean)
    )
    return np.array(steps), mean, se


def samples_at(runs: list[Run], steps: np.ndarray) -> np.ndarray:
    """train/samples at those iterations (0 at iteration 0)."""
    series = runs[0].series.get("train/samples", {})
    per_iteration = next((v / s for s, v in series.items() if s > 0), float("nan"))
    return np.array([series.get(int(s), s * per_iteration) for s in steps])


def evaluation_tags(runs: list[Run]) -> list[str]:
    """The ``eval/…`` figures the runs logged: the return first, then the task's own in the
    order they were logged; timings and the PI objective left out (`NOT_DRAWN`)."""
    found: dict[str, None] = {}
    for run in runs:
        found.update(dict.fromkeys(t for t in run.series if t.startswith("eval/")))
    own = [
        t for t in found if t != RETURN_TAG and t not in NOT_DRAWN and not t.startswith("eval/time")
    ]
    return ([RETURN_TAG] if RETURN_TAG in found else []) + own


def iterations_to_success(run: Run, level: float = SUCCESS_LEVEL) -> int | None:
    rates = run.series.get(SUCCESS_TAG, {})
    return next((s for s in sorted(rates) if rates[s] >= level), None)


def summarize(groups, tags: list[str]) -> list[dict]:
    """Per curve: seeds, final figures of ``tags`` (mean, s.e.), iterations to success per seed."""
    rows = []
    for key, runs in groups.items():
        row: dict = {
            "curve": curve_label(key),
            "seeds": len(runs),
            "not_completed": [
                f"{r.path.name}: {r.status}" for r in runs if r.status != "completed"
            ],
        }
        for tag in tags:
            finals = [r.series[tag][max(r.series[tag])] for r in runs if r.series.get(tag)]
            if finals:
                se = (
                    float(np.std(finals, ddof=1) / math.sqrt(len(finals)))
                    if len(finals) > 1
                    else 0.0
                )
                row[tag] = (float(np.mean(finals)), se)
        logged = [max(r.series[t]) for t in tags for r in runs if r.series.get(t)]
        row["iterations"] = max(logged, default=None)
        row["samples"] = max(runs[0].series.get("train/samples", {0: 0.0}).values())
        if any(r.series.get(SUCCESS_TAG) for r in runs):
            row["iterations_to_success"] = [iterations_to_success(r) for r in runs]
        rows.append(row)
    return rows


def _column_title(tag: str) -> str:
    if tag == RETURN_TAG:
        return "final return"
    return TITLES.get(tag, tag.removeprefix("eval/").replace("_", " "))


def _mean_and_se(tag: str, figure: tuple[float, float] | None) -> str:
    """``mean ± s.e.``: rates in percent, returns and other large figures without decimals."""
    if figure is None:
        return "–"
    mean, se = figure
    if tag.endswith("_rate"):
        return f"{100 * mean:.1f}% ± {100 * se:.1f}"
    if tag.endswith(("return", "pi_objective")) or abs(mean) >= 1000:
        return f"{mean:,.0f} ± {se:,.0f}"
    return f"{mean:.3f} ± {se:.3f}"


def summary_table(rows: list[dict], tags: list[str]) -> str:
    success = any("iterations_to_success" in row for row in rows)
    header = ["curve", "seeds", "iterations", *(_column_title(t) for t in tags)]
    header += ["iterations to 50% success"] if success else []
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        seeds = (
            f"{row['seeds']} ({len(row['not_completed'])} not completed)"
            if row["not_completed"]
            else row["seeds"]
        )
        cells = [
            row["curve"],
            str(seeds),
            str(row["iterations"]),
            *(_mean_and_se(t, row.get(t)) for t in tags),
        ]
        if success:
            reached = [i for i in row.get("iterations_to_success", []) if i is not None]
            cells.append(
                f"{int(np.median(reached))} (median; {len(reached)}/{row['seeds']} seeds)"
                if reached
                else f"not reached (0/{row['seeds']})"
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(
    groups,
    metrics: list[str],
    axes_x: list[str],
    title: str,
    dpi: int = 110,
    *,
    log_x: bool = False,
    samples_label: str = "samples",
) -> Figure:
    fig = Figure(figsize=(4.2 * len(metrics), 3.3 * len(axes_x)), dpi=dpi)
    FigureCanvasAgg(fig)
    for row, x_name in enumerate(axes_x):
        for col, tag in enumerate(metrics):
            ax = fig.add_subplot(len(axes_x), len(metrics), row * len(metrics) + col + 1)
            for key, runs in groups.items():
                steps, mean, se = mean_and_se(runs, tag)
                if not len(steps):
                    continue
                x = steps if x_name == "iteration" else samples_at(runs, steps)
                (line,) = ax.plot(x, mean, lw=1.5, label=f"{curve_label(key)} ({len(runs)})")
                ax.fill_between(x, mean - se, mean + se, color=line.get_color(), alpha=0.25, lw=0)
            ax.set_xlabel("iterations" if x_name == "iteration" else samples_label)
            if log_x:  # symlog: the initial policy sits at 0
                ax.set_xscale("symlog", linthresh=10)
            ax.set_title(TITLES.get(tag, tag), fontsize=9)
            if tag.endswith(("return", "pi_objective")):
                ax.set_yscale("symlog", linthresh=1e4)
            elif tag.endswith("_error"):  # balance_error, upright_error, …
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(fontsize=7, title="curve (seeds)", title_fontsize=7)
    fig.suptitle(f"{title}: mean ± standard error across seeds", fontsize=10)
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "sweep_dir", type=Path, nargs="+", help="one or more sweeps, drawn together"
    )
    parser.add_argument(
        "--x",
        choices=("iteration", "samples", "both", "auto"),
        default="auto",
        help="x axis; auto: both where the sweep varies N, else iterations",
    )
    parser.add_argument(
        "--metrics",
        help="comma-separated tags (default: eval/return and the task's own eval/ figures)",
    )
    parser.add_argument("--out", type=Path, help="output prefix (default SWEEP_DIR/plot)")
    parser.add_argument("--title", help="default: the sweep's folder names")
    parser.add_argument("--dpi", type=int, default=110, help="of the PNG")
    parser.add_argument("--log-x", action="store_true", help="logarithmic x axes")
    parser.add_argument(
        "--where",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keep only the jobs whose override KEY is VALUE (jobs without KEY stay)",
    )
    parser.add_argument(
        "--samples-label",
        default="samples",
        help='label of the samples axis, e.g. "real episodes" (model-based runs count those)',
    )
    args = parser.parse_args(argv)

    runs = [run for sweep in args.sweep_dir for run in load_sweep(sweep)]
    for condition in args.where:
        key, sep, value = condition.partition("=")
        if not sep:
            parser.error(f"--where {condition!r}: expected KEY=VALUE")
        runs = [r for r in runs if r.overrides.get(key, value) == value]
    if not runs:
        parser.error(f"no job is left after --where {args.where}")
    groups = group_runs(runs)
    varies_n = any(
        name in ("algorithm.num_samples", "+experiment/curve") for key in groups for name, _ in key
    )
    axes_x = {
        "auto": ["iteration", "samples"] if varies_n else ["iteration"],
        "both": ["iteration", "samples"],
    }.get(args.x, [args.x])
    title = args.title or " + ".join("/".join(d.resolve().parts[-2:]) for d in args.sweep_dir)
    figures = evaluation_tags(runs)  # the table's columns, whatever is drawn
    tags = args.metrics.split(",") if args.metrics else figures
    fig = plot(
        groups,
        tags,
        axes_x,
        title,
        dpi=args.dpi,
        log_x=args.log_x,
        samples_label=args.samples_label,
    )
    out = args.out or args.sweep_dir[0] / "plot"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out.with_suffix(".png"))
    fig.savefig(out.with_suffix(".pdf"))
    rows = summarize(groups, figures)
    table = summary_table(rows, figures)
    out.with_suffix(".md").write_text(f"# {title}\n\n{table}\n")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    print(table)
    print(f"wrote {out.with_suffix('.png')}, .pdf, .md, .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
