"""The paper-faithful config and what uses it: every option beyond the paper is off in
`algorithm=pireps_paper`, and every reproduction experiment runs exactly that algorithm,
whatever the default job (`algorithm=pireps`) becomes."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch
from helpers import compose_config
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.utils import instantiate
from omegaconf import OmegaConf

from pireps_torch.algorithms import PIREPS, ScheduledPIREPS, pool_over_time
from pireps_torch.algorithms.scheduled import pool_over_time_centred
from pireps_torch.distributed import accepts_group
from pireps_torch.policies import LinearGaussianPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import SwingUpTask
from pireps_torch.validation import ConfigError

ROOT = Path(__file__).resolve().parents[1]
# The reproduction experiments: the paper's figures, their quick variants and the curves.
REPRODUCTIONS = sorted(
    str(p.relative_to(ROOT / "conf" / "experiment").with_suffix(""))
    for p in (ROOT / "conf" / "experiment").rglob("*.yaml")
    if p.parts[-2] in ("experiment", "quick") and p.stem.startswith("fig")
)
# Comparisons of the paper-faithful algorithm with options beyond it (docs/beyond.md).
COMPARISONS = ("beyond_default", "beyond_low_noise")
# PIREPS's arguments that go beyond the paper, and the value that switches each off.
BEYOND_THE_PAPER = {"entropy_loss_bound": None, "time_pooling": 0}
# The paper's step-based PI-REPS (docs/algorithm.md §2, §5): N = 800, ε = 0.9.
PAPER = {
    "_target_": "pireps_torch.algorithms.PIREPS",
    "num_samples": 800,
    "kl_bound": 0.9,
    "weighting": "step",
    "use_features": True,
    "dual_solver": "newton",
    "dual_max_iterations": 200,
    "dual_tolerance": 1e-8,
    "dual_check_tolerance": 1e-6,
    "entropy_loss_bound": None,
    "time_pooling": 0,
    "pool_covariance": True,
}


def _algorithm(*overrides: str) -> dict:
    return OmegaConf.to_container(compose_config(*overrides).algorithm, resolve=True)


def _jobs(experiment: str):
    """Every job of an experiment's sweep: (its overrides, the composed config)."""
    cfg = compose_config(f"+experiment={experiment}", hydra=True)
    parser = OverridesParser.create()
    sweep = {
        key: [str(v) for v in parser.parse_override(f"{key}={value}").sweep_string_iterator()]
        for key, value in cfg.hydra.sweeper.params.items()
        if key != "seed"
    }
    for values in itertools.product(*sweep.values()):
        overrides = [f"{k}={v}" for k, v in zip(sweep, values, strict=True)]
        yield (
            overrides,
            compose_config(f"+experiment={experiment}", *overrides, "seed=0", hydra=True),
        )


def _pireps_node(cfg) -> dict | None:
    """The PIREPS a job runs (the nested one for model-based PI-REPS), or None (PI²)."""
    node = OmegaConf.to_container(cfg.algorithm, resolve=True)
    node = node.get("pireps", node)
    return node if node["_target_"] == PAPER["_target_"] else None


def test_the_paper_config_is_the_papers_algorithm_with_every_option_off():
    assert _algorithm("algorithm=pireps_paper") == PAPER
    assert instantiate(_algorithm("algorithm=pireps_paper")).constructor_arguments() == (
        PIREPS().constructor_arguments()
    )
    assert set(BEYOND_THE_PAPER) <= set(PAPER)


def test_the_constructor_defaults_are_the_paper():
    """`pt.PIREPS()` in Python stays the paper's algorithm, whatever pireps-train defaults to."""
    args = PIREPS().constructor_arguments()
    assert {k: args[k] for k in BEYOND_THE_PAPER} == BEYOND_THE_PAPER


@pytest.mark.parametrize("experiment", REPRODUCTIONS)
def test_every_reproduction_runs_the_paper_config(experiment):
    """Each job's PI-REPS is algorithm/pireps_paper plus only what the sweep itself sets."""
    jobs = list(_jobs(experiment))
    assert jobs
    for overrides, cfg in jobs:
        node = _pireps_node(cfg)
        if node is None:  # the PI² baselines of Fig. 1a
            assert cfg.algorithm._target_ == "pireps_torch.algorithms.PI2"
            continue
        assert {k: node[k] for k in BEYOND_THE_PAPER} == BEYOND_THE_PAPER, (experiment, overrides)
        differs = {k for k in PAPER if node[k] != PAPER[k]}
        assert differs <= {"num_samples", "kl_bound", "weighting", "use_features"}, differs


def test_the_reproductions_do_not_follow_the_default_job():
    """Changing algorithm/pireps (the default job) must not move any reproduction: none of
    them selects it, by the config group or by a sweep."""
    for experiment in (*REPRODUCTIONS, *COMPARISONS):
        for overrides, cfg in _jobs(experiment):
            assert cfg.hydra.runtime.choices.algorithm != "pireps", (experiment, overrides)
    for method in ("pireps", "pireps_episode", "pireps_no_features"):
        cfg = compose_config(f"+experiment/method={method}", hydra=True)
        assert cfg.hydra.runtime.choices.algorithm.startswith("pireps_"), method


@pytest.mark.parametrize("experiment", COMPARISONS)
def test_the_comparisons_set_the_paper_config_beside_an_option(experiment):
    settings = {}
    for overrides, cfg in _jobs(experiment):
        settings[overrides[0]] = {k: _pireps_node(cfg)[k] for k in BEYOND_THE_PAPER}
    assert settings.pop("algorithm=pireps_paper") == BEYOND_THE_PAPER
    assert len(settings) == 1 and next(iter(settings.values())) != BEYOND_THE_PAPER


@pytest.mark.parametrize(
    "variant", ["pireps_episode", "pireps_no_features", "pireps_pooled", "pireps_entropy"]
)
def test_the_variants_are_the_paper_config_plus_their_own_keys(variant):
    own = {k: v for k, v in _algorithm(f"algorithm={variant}").items() if PAPER[k] != v}
    assert len(own) == 1, own


def test_the_scheduled_config_with_no_schedule_is_the_paper_config():
    own = {
        k: v
        for k, v in _algorithm("algorithm=pireps_scheduled").items()
        if k not in PAPER or PAPER[k] != v
    }
    assert own == {
        "_target_": "pireps_torch.algorithms.ScheduledPIREPS",
        "num_samples_final": None,
        "kl_bound_final": None,
        "schedule_from": 1,
        "schedule_to": 1,
        "centred_pooling": False,
        "raw_pooled_covariance": False,
        "time_pooling_final": None,
        "centred_pooling_final": None,
        "pooling_switch": 1,
    }
    assert isinstance(instantiate(_algorithm("algorithm=pireps_scheduled")), ScheduledPIREPS)
    centred = _algorithm("algorithm=pireps_centred")
    assert {k: v for k, v in centred.items() if k not in PAPER or PAPER[k] != v} == {
        "_target_": "pireps_torch.algorithms.ScheduledPIREPS",
        "time_pooling": 2,
        "entropy_loss_bound": 0.005,
        "num_samples_final": None,
        "kl_bound_final": None,
        "schedule_from": 1,
        "schedule_to": 1,
        "centred_pooling": True,
        "raw_pooled_covariance": False,
        "time_pooling_final": None,
        "centred_pooling_final": None,
        "pooling_switch": 1,
    }


def _updates(algorithm, iterations: int):
    """Run ``iterations`` updates of ``algorithm`` on a short swing-up; the policy's buffers and
    the per-iteration metrics."""
    task = SwingUpTask(horizon=12, reward_steps=5)
    policy = LinearGaussianPolicy.for_task(task)
    generator = torch.Generator().manual_seed(3)
    state, history = algorithm.init_state(), []
    for iteration in range(1, iterations + 1):
        traj = rollout(task, policy, algorithm.rollouts_at(iteration), generator=generator)
        state, metrics = algorithm.update(task, policy, traj, state)
        history.append(metrics)
    return policy.state_dict(), history, state


def test_scheduled_pireps_without_a_schedule_is_pireps_bit_for_bit():
    plain, _, _ = _updates(PIREPS(num_samples=60, time_pooling=1), 3)
    scheduled, _, state = _updates(ScheduledPIREPS(num_samples=60, time_pooling=1), 3)
    assert plain.keys() == scheduled.keys()
    assert all(torch.equal(plain[k], scheduled[k]) for k in plain)
    assert state.updates == 3


def test_scheduled_pireps_follows_its_schedule():
    """N and ε at each iteration: initial up to schedule_from, final from schedule_to on,
    linear in between; the dual meets the iteration's ε (KL = ε where the bound is active)."""
    algorithm = ScheduledPIREPS(
        num_samples=40, num_samples_final=80, kl_bound=0.9, kl_bound_final=0.3,
        schedule_from=2, schedule_to=4,
    )  # fmt: skip
    assert [algorithm.rollouts_at(i) for i in range(1, 6)] == [40, 40, 60, 80, 80]
    assert [algorithm.kl_bound_at(i) for i in range(1, 6)] == pytest.approx(
        [0.9, 0.9, 0.6, 0.3, 0.3]
    )
    _, history, _ = _updates(algorithm, 5)
    assert [m["dual/num_samples"] for m in history] == [40, 40, 60, 80, 80]
    assert [m["dual/kl_mean"] for m in history] == pytest.approx(
        [0.9, 0.9, 0.6, 0.3, 0.3], abs=1e-4
    )
    assert algorithm.kl_bound == 0.9  # the update leaves the constructor's value


def test_scheduled_pireps_refuses_a_schedule_that_ends_before_it_starts():
    with pytest.raises(ConfigError, match="schedule_to must be >= schedule_from"):
        ScheduledPIREPS(schedule_from=10, schedule_to=5)
    with pytest.raises(ConfigError, match="num_samples_final"):
        ScheduledPIREPS(num_samples_final=1)


def test_centred_pooling_recovers_a_shared_gain_that_raw_pooling_misses():
    """Steps whose nominal state and control move (x̄_s, ū_s change with s) under one feedback
    K: the centred pooled fit gives K at every step, and each step's own means as the pooled
    set's means; raw pooling mistakes the drift for feedback."""
    horizon, n, m, h = 6, 3, 2, 2
    generator = torch.Generator().manual_seed(0)
    gain = torch.randn(m, n, generator=generator, dtype=torch.float64)
    z = torch.randn(horizon, 200, n, generator=generator, dtype=torch.float64)
    x_nominal = 3.0 * torch.randn(horizon, 1, n, generator=generator, dtype=torch.float64)
    u_nominal = 3.0 * torch.randn(horizon, 1, m, generator=generator, dtype=torch.float64)
    x, u = x_nominal + z, u_nominal + z @ gain.T
    weights = torch.rand(horizon, 200, generator=generator, dtype=torch.float64)
    weights = weights / weights.sum(-1, keepdim=True)
    px, pu, pw = pool_over_time_centred(x, u, weights, h)
    x_mean = torch.einsum("tn,tni->ti", weights, x)
    torch.testing.assert_close(torch.einsum("tn,tni->ti", pw, px), x_mean)
    fitted, raw = (
        LinearGaussianPolicy(horizon=horizon, state_dim=n, action_dim=m, dtype=torch.float64)
        for _ in range(2)
    )
    noise_cov = 0.01 * torch.eye(m, dtype=torch.float64)
    fitted.fit(px, pu, pw, noise_cov)
    raw.fit(*pool_over_time(x, u, weights, h), noise_cov)
    torch.testing.assert_close(fitted.gain, gain.expand(horizon, m, n), rtol=1e-6, atol=1e-6)
    assert (raw.gain - gain).abs().max() > 0.1


def test_raw_pooled_covariance_changes_the_exploration_only():
    """The centred fit's means are the same with the raw pooled covariance; its covariance
    holds the drift across the pooled steps, so it is larger."""
    centred = ScheduledPIREPS(num_samples=60, time_pooling=2, centred_pooling=True)
    raw = ScheduledPIREPS(
        num_samples=60, time_pooling=2, centred_pooling=True, raw_pooled_covariance=True
    )
    a, _, _ = _updates(centred, 1)
    b, _, _ = _updates(raw, 1)
    assert torch.equal(a["gain"], b["gain"]) and torch.equal(a["offset"], b["offset"])
    trace = lambda cov: torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1)  # noqa: E731 - local
    assert (trace(b["cov"]) >= trace(a["cov"]) - 1e-9).all()


def test_a_pooling_switch_runs_the_final_pooling_from_its_iteration_on():
    """Before ``pooling_switch`` the updates are those of the initial pooling, bit for bit;
    from it on each update is the final pooling's update of the same samples and policy."""
    switch = {"time_pooling": 2, "time_pooling_final": 1, "centred_pooling_final": True}
    early = ScheduledPIREPS(num_samples=60, pooling_switch=4, **switch)
    assert [early.pooling_at(i) for i in (1, 3, 4, 9)] == [
        (2, False),
        (2, False),
        (1, True),
        (1, True),
    ]
    plain, _, _ = _updates(ScheduledPIREPS(num_samples=60, time_pooling=2), 3)
    switched, history, _ = _updates(early, 3)
    assert all(torch.equal(plain[k], switched[k]) for k in plain)
    assert [m["policy/time_pooling"] for m in history] == [2, 2, 2]
    # at the switch: the same update as an algorithm that runs the final pooling throughout
    task = SwingUpTask(horizon=12, reward_steps=5)
    policies = [LinearGaussianPolicy.for_task(task) for _ in range(2)]
    traj = rollout(task, policies[0], 60, generator=torch.Generator().manual_seed(5))
    final = ScheduledPIREPS(num_samples=60, time_pooling=1, centred_pooling=True)
    at_switch = ScheduledPIREPS(num_samples=60, pooling_switch=1, **switch)
    _, metrics = at_switch.update(task, policies[0], traj, at_switch.init_state())
    final.update(task, policies[1], traj, final.init_state())
    a, b = (p.state_dict() for p in policies)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (metrics["policy/time_pooling"], metrics["policy/centred_pooling"]) == (1, 1)
    assert (at_switch.time_pooling, at_switch.centred_pooling) == (2, False)  # left as built
    # a switch to h = 0 is the paper's update from then on
    to_paper = ScheduledPIREPS(num_samples=60, time_pooling=2, time_pooling_final=0)
    paper = [LinearGaussianPolicy.for_task(task) for _ in range(2)]
    to_paper.update(task, paper[0], traj, to_paper.init_state())
    PIREPS(num_samples=60).update(task, paper[1], traj, PIREPS().init_state())
    a, b = (p.state_dict() for p in paper)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ConfigError, match="time_pooling_final"):
        ScheduledPIREPS(time_pooling_final=-1)


def test_the_default_job_pools_then_runs_the_papers_fit_for_its_last_50_iterations():
    """`pireps-train` with no arguments: the paper's PI-REPS plus time pooling h = 2 at
    N = 800 up to iteration 100 of 150, the paper's own-step fit (h = 0) at N = 1600 from 101
    on (docs/defaults.md); every other option off."""
    cfg = compose_config()
    own = {k: v for k, v in _algorithm().items() if k not in PAPER or PAPER[k] != v}
    assert own == {
        "_target_": "pireps_torch.algorithms.ScheduledPIREPS",
        "time_pooling": 2,
        "num_samples_final": 1600,
        "kl_bound_final": None,
        "schedule_from": 100,
        "schedule_to": 101,
        "centred_pooling": False,
        "raw_pooled_covariance": False,
        "time_pooling_final": 0,
        "centred_pooling_final": None,
        "pooling_switch": 101,
    }
    assert (cfg.iterations, cfg.eval_every, cfg.eval_samples) == (150, 50, 1000)
    assert cfg.iterations - _algorithm()["pooling_switch"] + 1 == 50
    algorithm = instantiate(_algorithm())
    assert [algorithm.pooling_at(i) for i in (1, 100, 101, 150)] == [
        (2, False), (2, False), (0, False), (0, False)
    ]  # fmt: skip
    assert [algorithm.rollouts_at(i) for i in (1, 100, 101, 150)] == [800, 800, 1600, 1600]
    assert [algorithm.kl_bound_at(i) for i in (1, 150)] == [0.9, 0.9]


class _Mirror:
    """Two processes holding the same samples (each with half of every weight)."""

    rank, size = 0, 2

    def sum(self, x):
        return 2 * x

    def max(self, x):
        return x

    def broadcast(self, x):
        return x


@pytest.mark.parametrize("raw_pooled_covariance", [False, True])
def test_centred_pooling_over_processes_is_the_one_process_fit(raw_pooled_covariance):
    """A data-parallel run takes ScheduledPIREPS (its update takes ``group``), and the centred
    fit's means and normalisation are over all processes: two processes with the same samples
    at half weight fit the one-process policy."""
    algorithm = ScheduledPIREPS(
        num_samples=60,
        time_pooling=2,
        centred_pooling=True,
        raw_pooled_covariance=raw_pooled_covariance,
    )
    assert accepts_group(algorithm.update)
    task = SwingUpTask(horizon=12, reward_steps=5)
    policies = [LinearGaussianPolicy.for_task(task) for _ in range(2)]
    traj = rollout(task, policies[0], 60, generator=torch.Generator().manual_seed(5))
    weights = torch.rand(12, 60, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    weights = weights / weights.sum(-1, keepdim=True)
    algorithm.fit_policy(task, policies[0], traj, weights)
    algorithm.fit_policy(task, policies[1], traj, weights / 2, group=_Mirror())
    a, b = (p.state_dict() for p in policies)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-10, atol=1e-10)
