"""The figure experiments: every sweep composes and builds, one runs, the plot and render tools draw."""

from __future__ import annotations

import importlib.util
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import compose_config as _compose
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from pireps_torch.cli import build
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.render import figure_to_rgb, swing_up_figure, swing_up_image
from pireps_torch.tasks import SwingUpTask

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("fig*.yaml"))
QUICK = sorted(f"quick/{p.stem}" for p in (ROOT / "conf" / "experiment" / "quick").glob("*.yaml"))


def _tool(name: str):
    """Import tools/<name>.py (not a package) to call its ``main`` in-process."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _sweep(experiment: str) -> dict[str, list[str]]:
    """The swept values of an experiment, as Hydra's sweeper expands them."""
    cfg = _compose(f"+experiment={experiment}", hydra=True)
    assert str(cfg.hydra.mode) == "RunMode.MULTIRUN"
    parser = OverridesParser.create()
    params = cfg.hydra.sweeper.params
    return {
        key: [str(v) for v in parser.parse_override(f"{key}={value}").sweep_string_iterator()]
        for key, value in params.items()
    }


def test_there_is_a_quick_variant_of_every_figure():
    assert EXPERIMENTS == [
        "fig1a",
        "fig1b",
        "fig3a",
        "fig3b",
        "fig4a",
        "fig4b",
        "fig4b_linear",
        "fig5",
    ]
    assert sorted(QUICK) == [f"quick/{e}" for e in EXPERIMENTS]


@pytest.mark.parametrize("experiment", EXPERIMENTS + QUICK)
def test_every_job_of_every_sweep_composes_and_builds(experiment):
    sweep = _sweep(experiment)
    seeds = sweep.pop("seed")
    assert len(seeds) == (3 if experiment.startswith("quick/") else 10)
    for values in itertools.product(*sweep.values()):
        overrides = [
            f"+experiment={experiment}",
            *(f"{k}={v}" for k, v in zip(sweep, values, strict=True)),
        ]
        cfg = _compose(*overrides, "seed=0")
        parts = build(cfg)
        assert cfg.progress is False
        if experiment.endswith("fig5"):
            assert parts["task"].num_links == 4


def test_the_sweeps_vary_what_the_figures_vary():
    assert _sweep("fig1a")["+experiment/method"] == [
        "pireps",
        "pireps_no_features",
        "pi2_feedback",
        "pi2_open_loop",
    ]
    assert _sweep("fig4a")["task.noise_std"] == [
        "0.025",
        "0.05",
        "0.1",
        "0.25",
        "0.5",
        "0.7071067811865476",
    ]
    assert _sweep("fig5")["algorithm.num_samples"] == ["500", "800", "1500"]
    assert _compose("+experiment=fig5").iterations == 400
    assert _compose("+experiment=fig1a").iterations == 100
    noise_only = _compose("+experiment=fig3b", "policy.init_std=0.001")
    assert build(noise_only)["policy"].exploration_std.max() <= 1e-3 + 1e-12


# The flat files these configs were before they extended a base (their keys, in order).
PIREPS_FLAT = {
    "_target_": "pireps_torch.algorithms.PIREPS",
    "num_samples": 800,
    "kl_bound": 0.9,
    "weighting": "step",
    "use_features": True,
    "dual_solver": "newton",
    "dual_max_iterations": 200,
    "dual_tolerance": 1e-8,
    "dual_check_tolerance": 1e-6,
}
# algorithm/pireps now declares every PIREPS argument; these are the constructor's defaults.
PIREPS_DEFAULTS = {"entropy_loss_bound": None, "time_pooling": 0, "pool_covariance": True}
DOUBLE_LINK_FLAT = {
    "_target_": "pireps_torch.tasks.SwingUpTask",
    "num_links": 2,
    "dt": 0.066,
    "horizon": 70,
    "torque_limit": 10.0,
    "friction": 0.025,
    "link_length": 1.0,
    "link_mass": 1.0,
    "inertia": "rod",
    "integrator": "semi_implicit_euler",
    "substeps": 10,
    "noise_std": 0.7071067811865476,
    "temperature": 1.0,
    "angle_weight": 10000.0,
    "velocity_weight": 0.0,
    "reward_steps": 20,
    "initial_angle_spread": 0.05,
    "initial_velocity_spread": 0.1,
    "success_threshold": 0.15,
    "clip_command": False,
    "compile": False,
    "dtype": "float64",
    "device": "cpu",
}


def _node(*overrides: str, key: str) -> list:
    """The composed node ``key``, resolved, as (key, value) pairs in order."""
    return list(OmegaConf.to_container(_compose(*overrides)[key], resolve=True).items())


@pytest.mark.parametrize(
    ("algorithm", "own"),
    [
        ("pireps_paper", {}),
        ("pireps_pooled", {"time_pooling": 2}),
        ("pireps_entropy", {"entropy_loss_bound": 0.05}),
        ("pireps_beyond", {"entropy_loss_bound": 0.05, "time_pooling": 2}),
        ("pireps_episode", {"weighting": "episode"}),
        ("pireps_no_features", {"use_features": False}),
    ],
)
def test_the_pireps_variants_are_the_base_plus_their_own_keys(algorithm, own):
    expected = {**PIREPS_FLAT, **PIREPS_DEFAULTS, **own}
    assert _node(f"algorithm={algorithm}", key="algorithm") == list(expected.items())


def test_the_quad_link_is_the_double_link_with_four_links_and_20_nm():
    expected = {**DOUBLE_LINK_FLAT, "num_links": 4, "torque_limit": 20.0}
    assert _node("task=quad_link", key="task") == list(expected.items())
    toolbox = dict(_node("task=quad_link_toolbox", key="task"))
    assert (toolbox["num_links"], toolbox["dt"], toolbox["substeps"], toolbox["clip_command"]) == (
        4,
        0.033,
        330,
        True,
    )


def test_model_based_nests_a_full_pireps_and_a_model_learner():
    node = dict(_node("algorithm=pireps_model_based", key="algorithm"))
    assert node["pireps"] == {**PIREPS_FLAT, **PIREPS_DEFAULTS, "num_samples": 1000}
    assert node["model"]["_target_"] == "pireps_torch.algorithms.models.LinearModelLearner"
    assert node["torque_limit"] == 10.0  # the task's
    ensemble = dict(
        _node(
            "algorithm=pireps_model_based",
            "algorithm/model=ensemble",
            "task=quad_link",
            key="algorithm",
        )
    )
    assert ensemble["model"]["angle_dims"] == 4 and ensemble["torque_limit"] == 20.0
    pooled = dict(
        _node("algorithm=pireps_model_based", "algorithm.pireps.time_pooling=2", key="algorithm")
    )
    assert pooled["pireps"]["time_pooling"] == 2


@pytest.mark.parametrize("figure", EXPERIMENTS)
def test_a_quick_experiment_is_the_full_one_with_3_seeds(figure):
    """quick/<figure> = experiment/<figure> + the shared quick overlay (+ its own subset)."""
    full, quick = (
        _compose(f"+experiment={figure}", hydra=True),
        _compose(f"+experiment=quick/{figure}", hydra=True),
    )
    own = {"fig3b": {"iterations": 50}, "fig5": {"iterations": 100, "eval_every": 5}}.get(
        figure, {}
    )
    for key in ("task", "algorithm", "policy", "iterations", "eval_every", "progress", "seed"):
        assert quick[key] == own.get(key, full[key]), key
    assert quick.hydra.sweep.dir.startswith(f"multirun/quick/{figure}/")
    assert full.hydra.sweep.dir.startswith(f"multirun/{figure}/")
    full_sweep, quick_sweep = _sweep(figure), _sweep(f"quick/{figure}")
    assert quick_sweep.pop("seed") == ["0", "1", "2"] and full_sweep.pop("seed") == [
        str(i) for i in range(10)
    ]
    if figure != "fig1b":  # the quick fig1b sweeps three curves instead (experiment/curve)
        assert list(quick_sweep) == list(full_sweep)
        for key, values in quick_sweep.items():
            assert set(values) <= set(full_sweep[key]), key


def _fake_sweep(root: Path) -> None:
    """Two curves (ε = 0.3, 0.9) × two seeds, metrics.json only, evaluations at 0, 5, 10."""
    for job, (eps, seed) in enumerate(itertools.product(("0.3", "0.9"), ("0", "1"))):
        path = root / str(job)
        (path / ".hydra").mkdir(parents=True)
        (path / ".hydra" / "overrides.yaml").write_text(
            f"- algorithm.kl_bound={eps}\n- seed={seed}\n- +experiment=quick/fig3a\n"
        )
        offset = float(job)
        history = [
            {
                "iteration": it,
                "train/samples": 100.0 * it,
                "eval/return": -1000.0 * (10 - it) - offset,
                "eval/balance_error": 1.0 / (1 + it),
                "eval/success_rate": it / 10,
            }
            for it in (0, 5, 10)
        ]
        (path / "metrics.json").write_text(
            json.dumps({"config": {"seed": int(seed)}, "status": "completed", "history": history})
        )


def test_plot_tool_draws_a_fake_sweep(tmp_path, capsys):
    _fake_sweep(tmp_path)
    assert _tool("plot_experiment").main([str(tmp_path), "--x", "both"]) == 0
    for suffix in (".png", ".pdf", ".md", ".json"):
        assert (tmp_path / f"plot{suffix}").stat().st_size > 0
    rows = json.loads((tmp_path / "plot.json").read_text())
    assert [r["curve"] for r in rows] == ["ε=0.3", "ε=0.9"]
    # ε = 0.3 holds jobs 0 and 1: final returns −0 − 0 and −0 − 1.
    mean, se = rows[0]["eval/return"]
    assert mean == pytest.approx(-0.5) and se == pytest.approx(
        np.std([0.0, 1.0], ddof=1) / np.sqrt(2)
    )
    assert rows[1]["iterations_to_success"] == [5, 5]  # success rate 0.5 first at iteration 5
    assert "| ε=0.9 | 2 | 10 |" in capsys.readouterr().out


def test_plot_tool_draws_several_sweeps_together_and_filters_jobs(tmp_path, capsys):
    first, second = tmp_path / "a", tmp_path / "b"
    _fake_sweep(first)
    _fake_sweep(second)
    for overrides in second.glob("*/.hydra/overrides.yaml"):  # the second is another experiment
        overrides.write_text(overrides.read_text().replace("quick/fig3a", "quick/fig4b"))
    out = tmp_path / "both"
    args = [
        str(first),
        str(second),
        "--where",
        "algorithm.kl_bound=0.9",
        "--x",
        "samples",
        "--log-x",
        "--samples-label",
        "real episodes",
        "--out",
        str(out),
    ]
    assert _tool("plot_experiment").main(args) == 0
    rows = json.loads(out.with_suffix(".json").read_text())
    # ε = 0.3 is filtered out of both sweeps; the two experiments are two curves
    assert sorted((r["curve"], r["seeds"]) for r in rows) == [
        ("model-based, MLP ensemble", 2),
        ("quick/fig3a", 2),
    ]
    with pytest.raises(SystemExit):
        _tool("plot_experiment").main([str(first), "--where", "algorithm.kl_bound=7"])
    assert "no job is left" in capsys.readouterr().err


def test_render_draws_the_arm_at_successive_steps():
    task = SwingUpTask(num_links=2)
    policy = LinearGaussianPolicy(
        horizon=task.horizon, state_dim=task.state_dim, action_dim=task.action_dim
    )
    fig = swing_up_figure(task, policy, generator=torch.Generator().manual_seed(0), dpi=50)
    assert [ax.get_title() for ax in fig.axes] == [
        "(a) time steps 1 to 25",
        "(b) time steps 36 to 70",
    ]
    assert len(fig.axes[0].lines) == 2 * 25 + 1  # links and joints per step, and the base
    image = swing_up_image(task, policy, generator=torch.Generator().manual_seed(0), dpi=50)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.min() < 100  # something was drawn on the white canvas
    assert figure_to_rgb(fig).shape == image.shape


def test_one_quick_sweep_runs_and_its_outputs_plot_and_render(tmp_path):
    """The real pipeline at toy size: a multirun of the fig1a sweep (one seed), plot, render."""
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable,
        "-m",
        "pireps_torch.cli",
        "+experiment=quick/fig1a",
        "hydra.sweeper.params.seed=0",
        "iterations=2",
        "eval_every=1",
        "algorithm.num_samples=30",
        "eval_samples=10",
        f"hydra.sweep.dir={sweep}",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 4 and all((j / "checkpoint.pt").is_file() for j in jobs)
    assert _tool("plot_experiment").main([str(sweep)]) == 0
    rows = json.loads((sweep / "plot.json").read_text())  # read from the TensorBoard events
    assert [r["curve"] for r in rows] == ["PI-REPS", "No features", "PI² feedback", "PI² open loop"]
    assert all(r["iterations"] == 2 for r in rows)
    args = [str(jobs[-1]), "--gif", "--out", str(tmp_path / "arm.png"), "--dpi", "40"]
    assert _tool("render_policy").main(args) == 0
    assert (tmp_path / "arm.png").stat().st_size > 0 and (tmp_path / "arm.gif").stat().st_size > 0
