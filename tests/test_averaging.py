"""The running mean of the policy over the iterations (``average_from``): what it averages,
that it is what is evaluated, stored and reloaded, that resume continues it exactly, and the
errors. Runs are tiny (the double integrator, 12 steps, 48 samples)."""

from __future__ import annotations

import pytest
import torch
from helpers import tiny_run_parts

from pireps_torch.api import train
from pireps_torch.checkpoint import AVERAGE_KEY, load_checkpoint, load_policy, save_checkpoint
from pireps_torch.training import Callback
from pireps_torch.training.averaging import PolicyAverage
from pireps_torch.training.persistence import config_differences
from pireps_torch.validation import ConfigError

pytestmark = pytest.mark.usefixtures("one_math_thread")


def _parts():
    return tiny_run_parts()


class Iterates(Callback):
    """Each iteration's updated policy state, and the policy each evaluation evaluated."""

    def __init__(self) -> None:
        self.states: dict[int, dict[str, torch.Tensor]] = {}
        self.evaluated: dict[int, dict[str, torch.Tensor]] = {}

    def on_update_end(self, trainer, iteration, metrics):
        self.states[iteration] = {k: v.clone() for k, v in trainer.policy.state_dict().items()}
        if "eval/return" in metrics:
            self.evaluated[iteration] = {
                k: v.clone() for k, v in trainer.result_policy.state_dict().items()
            }


def _mean(states):
    return {k: torch.stack([s[k] for s in states]).mean(0) for k in states[0]}


def _close(a, b, rtol=1e-12):
    return all(torch.allclose(a[k], b[k], rtol=rtol, atol=1e-14) for k in a)


def test_the_mean_is_the_arithmetic_mean_of_the_iterates_from_start_on():
    _, policy, _ = _parts()
    average = PolicyAverage(policy, start=3)
    g = torch.Generator().manual_seed(0)
    seen = []
    for iteration in range(1, 8):
        with torch.no_grad():
            for value in policy.state_dict().values():
                value.copy_(torch.rand(value.shape, generator=g, dtype=value.dtype))
            policy.cov.copy_(policy.cov @ policy.cov.transpose(-1, -2) + torch.eye(1))
        average.update(policy, iteration)
        if iteration >= 3:
            seen.append({k: v.clone() for k, v in policy.state_dict().items()})
    assert average.count == 5
    assert _close(average.policy.state_dict(), _mean(seen))
    assert average.current(policy) is average.policy


def test_a_run_evaluates_stores_and_reloads_the_mean(tmp_path):
    task, policy, algorithm = _parts()
    record = Iterates()
    summary = train(
        task,
        policy,
        algorithm,
        iterations=6,
        output_dir=tmp_path,
        eval_every=2,
        eval_samples=16,
        average_from=3,
        callbacks=[record],
    )
    iterates = record.states
    # before average_from the evaluation sees the iterate, from then on the mean so far
    assert _close(record.evaluated[2], iterates[2], rtol=0)
    assert _close(record.evaluated[4], _mean([iterates[3], iterates[4]]))
    mean = _mean([iterates[i] for i in (3, 4, 5, 6)])
    assert _close(record.evaluated[6], mean)
    saved = load_checkpoint(tmp_path)
    assert saved[AVERAGE_KEY]["count"] == 4
    for key, value in iterates[6].items():  # the iterate, for resume
        assert torch.equal(saved["policy_state"][key], value), key
    loaded = load_policy(tmp_path)
    assert _close(loaded.state_dict(), mean)
    assert _close(load_policy(tmp_path, iterate=True).state_dict(), iterates[6], rtol=0)
    rows = {row["iteration"]: row for row in saved["history"]}
    assert [rows[i]["train/averaged_iterates"] for i in range(1, 7)] == [0, 0, 1, 2, 3, 4]
    assert summary["final"]["eval/return"] == rows[6]["eval/return"]


def test_a_resumed_run_continues_the_mean_exactly(tmp_path):
    task, straight, algorithm = _parts()
    train(
        task,
        straight,
        algorithm,
        iterations=6,
        output_dir=tmp_path / "straight",
        eval_samples=16,
        eval_every=2,
        average_from=2,
        checkpoint_every=1,
    )
    task, split, algorithm = _parts()
    kwargs = {"eval_samples": 16, "eval_every": 2, "average_from": 2, "checkpoint_every": 1}
    train(task, split, algorithm, iterations=4, output_dir=tmp_path / "split", **kwargs)
    summary = train(
        task,
        split,
        algorithm,
        iterations=6,
        output_dir=tmp_path / "split",
        resume_from=tmp_path / "split",
        **kwargs,
    )
    assert summary["resumed_from"] == [4]
    a, b = load_checkpoint(tmp_path / "straight"), load_checkpoint(tmp_path / "split")
    assert a[AVERAGE_KEY]["count"] == b[AVERAGE_KEY]["count"] == 5
    for key, value in a[AVERAGE_KEY]["state"].items():
        assert torch.equal(b[AVERAGE_KEY]["state"][key], value), key
    assert a["history"][-1]["eval/return"] == b["history"][-1]["eval/return"]


def test_average_from_past_the_run_is_refused(tmp_path):
    task, policy, algorithm = _parts()
    with pytest.raises(ConfigError, match=r"average_from=7 is past iterations=6"):
        train(task, policy, algorithm, iterations=6, output_dir=tmp_path, average_from=7)
    with pytest.raises(ConfigError, match="average_from"):
        train(task, policy, algorithm, iterations=6, output_dir=tmp_path, average_from=0)


def _resume(parts, run_dir, **kwargs):
    task, policy, algorithm = parts
    return train(
        task, policy, algorithm, iterations=5, output_dir=run_dir, resume_from=run_dir, **kwargs
    )


def test_resuming_with_another_average_from_is_refused(tmp_path):
    task, policy, algorithm = parts = _parts()
    train(task, policy, algorithm, iterations=3, output_dir=tmp_path, eval_samples=16)
    with pytest.raises(ConfigError, match="average_from"):
        _resume(parts, tmp_path, eval_samples=16, average_from=2)


def test_a_malformed_mean_in_the_checkpoint_is_refused(tmp_path):
    task, policy, algorithm = parts = _parts()
    kwargs = {"eval_samples": 16, "average_from": 2}
    train(task, policy, algorithm, iterations=3, output_dir=tmp_path, **kwargs)
    payload = load_checkpoint(tmp_path)
    payload[AVERAGE_KEY]["count"] = 7
    own = {"format", "iteration", "policy_class", "policy_kwargs", "policy_state"}
    extra = {k: v for k, v in payload.items() if k not in own}
    save_checkpoint(tmp_path / "checkpoint.pt", policy=policy, iteration=3, extra=extra)
    with pytest.raises(ConfigError, match=r"count is 7, average_from=2 at iteration 3 gives 2"):
        _resume(parts, tmp_path, **kwargs)


def test_a_setting_the_saved_config_lacks_matches_null():
    assert config_differences({"seed": 0}, {"seed": 0, "average_from": None}) == []
    assert config_differences({"seed": 0}, {"seed": 0, "average_from": 5}) == [
        "average_from: '(unset)' -> 5"
    ]
