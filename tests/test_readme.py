"""The README's Python examples run as written, at toy size: the one-call API ("In Python")
and the loop of your own ("Using the library without Hydra"); and the complete task of
docs/custom_tasks.md (a point mass on `TaskDefaults`)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from pireps_torch.training.callbacks import SwingUpPictureCallback

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _python_block(section: str, page: Path = README) -> str:
    """The first ```python block after the heading ``section`` of ``page``."""
    text = page.read_text(encoding="utf-8")
    start = text.index(f"\n## {section}\n")
    match = re.compile(r"```python\n(.*?)```", re.S).search(text, start)
    assert match is not None, f"README section {section!r} has no python block"
    return match.group(1)


def _shrink(code: str, replacements: dict[str, str]) -> str:
    """``code`` with each key replaced by its value; every key must occur (so that a change
    of the README that the test no longer shrinks fails here, not by running for minutes)."""
    for old, new in replacements.items():
        assert old in code, f"the README example no longer contains {old!r}"
        code = code.replace(old, new)
    return code


def test_the_in_python_example_trains_reloads_and_runs_the_policy(tmp_path, monkeypatch):
    code = _shrink(
        _python_block("In Python"),
        {
            "pt.PIREPS()": "pt.PIREPS(num_samples=60)",
            "iterations=100,": "iterations=2, eval_every=1, eval_samples=10,",
        },
    )
    monkeypatch.chdir(tmp_path)  # output_dir="runs/double_link" lands here
    # The final picture (matplotlib, a third of this test's time) is not what it checks.
    monkeypatch.setattr(SwingUpPictureCallback, "on_training_end", lambda self, trainer: None)
    namespace: dict = {}
    exec(compile(code, "README.md: In Python", "exec"), namespace)
    summary, task, x, u = (namespace[k] for k in ("summary", "task", "x", "u"))
    assert summary["status"] == "completed"
    assert {"eval/balance_error", "eval/success_rate"} <= set(summary["final"])
    assert (tmp_path / "runs" / "double_link" / "checkpoint.pt").is_file()
    assert x.shape == (1, task.state_dim) and bool(x.isfinite().all())
    limit = task.dynamics.torque_limit
    assert bool((u.abs() <= limit).all())  # saturate clipped the command


def test_the_library_without_hydra_example_runs(tmp_path):
    run = tmp_path / "run"
    code = _shrink(
        _python_block("Using the library without Hydra"),
        {
            "num_samples=800": "num_samples=60",
            "range(100)": "range(2)",
            "evaluate(task, policy, 1000,": "evaluate(task, policy, 10,",
            '"outputs/2026-12-13/10-00-00"': repr(str(run)),
        },
    )
    import pireps_torch as pt
    from pireps_torch.checkpoint import save_checkpoint

    run.mkdir()  # a run directory holding a checkpoint, for the example's load_policy
    save_checkpoint(
        run / "checkpoint.pt",
        policy=pt.LinearGaussianPolicy.for_task(pt.SwingUpTask()),
        iteration=0,
    )
    namespace: dict = {}
    exec(compile(code, "README.md: Using the library without Hydra", "exec"), namespace)
    assert namespace["x"].shape == (1, 4) and bool(namespace["x"].isfinite().all())


def test_the_custom_task_guide_s_point_mass_trains_and_saturates(tmp_path, monkeypatch):
    code = _shrink(
        _python_block("The two protocols", ROOT / "docs" / "custom_tasks.md"),
        {"num_samples=200": "num_samples=30", "iterations=20,": "iterations=2, eval_samples=10,"},
    )
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "docs/custom_tasks.md: PointMassTask", "exec"), namespace)
    task, summary = namespace["task"], namespace["summary"]
    assert summary["status"] == "completed" and "eval/final_distance" in summary["final"]
    assert (task.state_dim, task.action_dim, task.clip_command) == (2, 1, False)
    assert namespace["pt"].describe(task)["kwargs"] == {"noise_std": 0.5, "limit": 5.0}


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-q"]))
