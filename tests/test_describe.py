"""Self-describing components, checkpoints that rebuild any policy, and checks at assembly."""

from __future__ import annotations

import copy
import inspect
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

import pireps_torch as pt
from pireps_torch import checkpoint
from pireps_torch.algorithms import PI2, PIREPS
from pireps_torch.checkpoint import CheckpointError, load_policy, register_policy, save_checkpoint
from pireps_torch.compatibility import check_compatible
from pireps_torch.describe import DescriptionError, SelfDescribing, describe, rebuild
from pireps_torch.dynamics import LinearGaussianDynamics, NLinkPendulum
from pireps_torch.policies import LinearGaussianPolicy, MixturePolicy, MLPPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks import LinearQuadraticTask, ObstacleTask, SwingUpTask, double_integrator
from pireps_torch.trainer import Trainer
from pireps_torch.validation import ConfigError

F64 = torch.float64
CONF = Path(__file__).resolve().parents[1] / "conf"


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _small_task() -> LinearQuadraticTask:
    return double_integrator(horizon=6)


SHIPPED = {
    "swing_up": lambda: SwingUpTask(
        num_links=3, horizon=9, reward_steps=4, clip_command=True, dtype="float32"
    ),
    "linear_quadratic": _small_task,
    "obstacle": lambda: ObstacleTask(horizon=8, goal_steps=2),
    "n_link": lambda: NLinkPendulum(
        num_links=2, dt=0.05, torque_limit=[3.0, 4.0], link_masses=[1.0, 2.0]
    ),
    "linear_dynamics": lambda: LinearGaussianDynamics(
        A=torch.eye(2, dtype=F64),
        B=torch.ones(2, 1, dtype=F64),
        noise_cov=0.1 * torch.eye(2),
        dt=0.1,
    ),
    "linear_gaussian": lambda: LinearGaussianPolicy(
        horizon=6, state_dim=2, action_dim=1, init_std=0.5
    ),
    "mlp": lambda: MLPPolicy(horizon=6, state_dim=2, action_dim=1, hidden_sizes=(8, 4), seed=3),
    "mixture": lambda: MixturePolicy(horizon=6, state_dim=2, action_dim=1, num_components=3),
    "pireps": lambda: PIREPS(num_samples=40, kl_bound=0.5, entropy_loss_bound=0.1),
    "pi2": lambda: PI2(num_samples=30, open_loop=True),
}


# ---- describe and rebuild ---------------------------------------------------------------


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_component_describes_itself_and_rebuilds(name):
    obj = SHIPPED[name]()
    description = describe(obj)
    assert description["class"] == f"{type(obj).__module__}.{type(obj).__qualname__}"
    parameters = set(inspect.signature(type(obj).__init__).parameters) - {"self"}
    assert set(description["kwargs"]) == parameters  # every argument, defaults included
    checkpoint.check_plain(description, "description")  # fits a weights_only checkpoint
    again = rebuild(description)
    assert type(again) is type(obj) and describe(again) == description


def test_rebuilt_task_and_policy_behave_identically():
    task = SHIPPED["swing_up"]()
    again = rebuild(describe(task))
    torch.testing.assert_close(
        again.initial_state(4, _generator(1)), task.initial_state(4, _generator(1)), rtol=0, atol=0
    )
    policy = LinearGaussianPolicy.for_task(task)
    a = rollout(task, policy, 5, generator=_generator(2))
    b = rollout(again, policy, 5, generator=_generator(2))
    assert torch.equal(a.states, b.states) and torch.equal(a.rewards, b.rewards)


def test_a_copy_keeps_its_description_and_a_non_plain_argument_is_named():
    policy = SHIPPED["mlp"]()
    assert describe(copy.deepcopy(policy)) == describe(policy)

    class Holder(SelfDescribing):
        def __init__(self, *, fn=None) -> None:
            self.fn = fn

    with pytest.raises(DescriptionError, match=r"Holder\(fn=…\) is a builtins.function"):
        describe(Holder(fn=lambda x: x))
    with pytest.raises(DescriptionError, match="does not state its constructor arguments"):
        describe(object())


def test_rebuild_refuses_a_class_it_was_not_given():
    description = {"class": "os.system", "kwargs": {}}
    with pytest.raises(
        DescriptionError,
        match=r"'os.system' is not one of the built-in classes.*allowed=\[system\]",
    ):
        rebuild(description)


def test_defaults_are_the_papers_double_link_and_pireps():
    task_yaml = OmegaConf.to_container(OmegaConf.load(CONF / "task" / "double_link.yaml"))
    # pireps.yaml (the default) extends pireps_paper.yaml, which holds every key
    algorithm_yaml = OmegaConf.to_container(
        OmegaConf.load(CONF / "algorithm" / "pireps_paper.yaml")
    )
    task_args = SwingUpTask().constructor_arguments()
    for key, value in task_yaml.items():
        if key not in ("_target_", "dtype", "device"):
            assert task_args[key] == value, key
    algorithm_args = PIREPS().constructor_arguments()
    for key, value in algorithm_yaml.items():
        if key not in ("_target_", "defaults"):
            assert algorithm_args[key] == value, key


def test_for_task_takes_horizon_dimensions_dtype_and_device():
    task = SwingUpTask(num_links=3, horizon=11, reward_steps=5, dtype="float32")
    for family in (LinearGaussianPolicy, MLPPolicy, MixturePolicy):
        policy = family.for_task(task, init_std=2.0)
        assert (policy.horizon, policy.state_dim, policy.action_dim) == (11, 6, 3)
        assert policy.cov.dtype == torch.float32 and policy.exploration_std[0, 0] == 2.0
        check_compatible(task=task, policy=policy, algorithm=PIREPS())


# ---- saturation -------------------------------------------------------------------------


def test_task_saturate_applies_the_limit_the_simulation_applies():
    u = torch.tensor([[12.0, -30.0], [1.0, -2.0]], dtype=F64)
    expected = torch.tensor([[10.0, -10.0], [1.0, -2.0]], dtype=F64)
    for clip_command in (False, True):
        task = SwingUpTask(clip_command=clip_command)
        assert torch.equal(task.saturate(u), expected)
    x = torch.zeros(2, 4, dtype=F64)
    assert torch.equal(
        SwingUpTask().dynamics.step(0, x, u), SwingUpTask().dynamics.step(0, x, expected)
    )
    assert torch.equal(_small_task().saturate(u[:, :1] * 100), u[:, :1] * 100)  # no limit


# ---- rollout and a noisy dynamics -------------------------------------------------------


def test_rollout_passes_its_generator_to_a_noisy_dynamics():
    task = _small_task()
    task.dynamics = LinearGaussianDynamics(
        A=task.A, B=task.B, noise_cov=0.01 * torch.eye(2, dtype=F64), dt=0.1
    )
    policy = LinearGaussianPolicy.for_task(task)
    torch.manual_seed(123)
    global_state = torch.get_rng_state()
    first = rollout(task, policy, 50, generator=_generator(5))
    second = rollout(task, policy, 50, generator=_generator(5))
    assert torch.equal(torch.get_rng_state(), global_state)  # the global RNG was not drawn from
    assert torch.equal(first.states, second.states)
    quiet = rollout(_small_task(), policy, 50, generator=_generator(5))
    assert not torch.equal(first.states[2:], quiet.states[2:])  # the process noise acted


# ---- checkpoints of any policy ----------------------------------------------------------


class ClippedLG(LinearGaussianPolicy):
    """A user's policy: a linear-Gaussian law whose commands are clipped to ±clip."""

    def __init__(self, *, clip: float = 1.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.clip = float(clip)

    def mean(self, t: int, x: torch.Tensor) -> torch.Tensor:
        return super().mean(t, x).clamp(-self.clip, self.clip)


def _trained(policy, task, iterations=2):
    state = PIREPS(num_samples=30).init_state()
    for i in range(iterations):
        traj = rollout(task, policy, 30, generator=_generator(i))
        state, _ = PIREPS(num_samples=30).update(task, policy, traj, state)
    return policy


def test_trainer_checkpoint_reloads_into_the_same_policy(tmp_path):
    task = _small_task()
    policy = MLPPolicy.for_task(task, hidden_sizes=[8], epochs=2, batch_size=0, seed=2)
    trainer = Trainer(
        task=task,
        policy=policy,
        algorithm=PIREPS(num_samples=24),
        output_dir=tmp_path,
        iterations=2,
        eval_every=2,
        eval_samples=8,
        checkpoint_every=2,
    )
    trainer.run()
    loaded = load_policy(tmp_path)
    assert (
        type(loaded) is MLPPolicy
        and loaded.constructor_arguments() == policy.constructor_arguments()
    )
    x = task.initial_state(7, _generator(9))
    for t in range(task.horizon):
        assert torch.equal(loaded.act(t, x), policy.act(t, x))


def test_a_users_policy_round_trips_when_allowed_and_is_refused_when_not(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint, "_REGISTERED_POLICIES", {})
    task = _small_task()
    policy = _trained(ClippedLG.for_task(task, clip=0.3, init_std=0.7), task)
    save_checkpoint(tmp_path / "checkpoint.pt", policy=policy, iteration=2)
    name = f"{__name__}.ClippedLG"
    with pytest.raises(CheckpointError, match=rf"'{name}' is not allowed") as refused:
        load_policy(tmp_path)
    assert "allowed=[ClippedLG]" in str(refused.value) and "register_policy(ClippedLG)" in str(
        refused.value
    )
    x = task.initial_state(5, _generator(3))
    loaded = load_policy(tmp_path, allowed=[ClippedLG])
    assert type(loaded) is ClippedLG and loaded.clip == 0.3
    register_policy(ClippedLG)
    registered = load_policy(tmp_path)
    for again in (loaded, registered):
        for t in range(task.horizon):
            assert torch.equal(again.act(t, x), policy.act(t, x))


def test_a_checkpoint_written_with_config_kwargs_still_loads(tmp_path):
    # what the command line wrote before policies described themselves: the config's
    # arguments without dtype and device, which come from the tensors
    policy = _trained(LinearGaussianPolicy.for_task(_small_task(), min_std=0.01), _small_task())
    payload = {
        "format": checkpoint.FORMAT,
        "iteration": 2,
        "policy_class": "pireps_torch.policies.linear_gaussian.LinearGaussianPolicy",
        "policy_kwargs": {
            "init_std": 1.0,
            "min_std": 0.01,
            "ridge": 1e-8,
            "feedback": True,
            "horizon": 6,
            "state_dim": 2,
            "action_dim": 1,
        },
        "policy_state": policy.state_dict(),
    }
    torch.save(payload, tmp_path / "checkpoint.pt")
    loaded = load_policy(tmp_path)
    x = torch.randn(4, 2, dtype=F64, generator=_generator(0))
    assert torch.equal(loaded.act(3, x), policy.act(3, x)) and loaded.min_std == 0.01


# ---- checks at assembly -----------------------------------------------------------------


class _FitOnly(torch.nn.Module):
    """A policy with every `Policy` member but no exploration covariance or batched means."""

    horizon, state_dim, action_dim = 6, 2, 1

    def mean(self, t, x):
        return x[..., :1] * 0

    act = mean

    def sample(self, t, x, generator=None):
        return self.mean(t, x)

    def log_prob(self, x, u_total, noise_cov):
        return x[..., 0] * 0

    def fit(self, *args):
        return {}

    def constructor_arguments(self):
        return {}


@pytest.mark.parametrize(
    ("algorithm", "policy", "match"),
    [
        (
            PIREPS(entropy_loss_bound=0.1),
            _FitOnly,
            r"algorithm.entropy_loss_bound needs .*HasExplorationCovariance.*_FitOnly does not fit: it has no cov, fit_exploration",
        ),
        (
            PIREPS(time_pooling=1, pool_covariance=False),
            lambda: MixturePolicy(horizon=6, state_dim=2, action_dim=1),
            r"algorithm.pool_covariance=false needs .*MixturePolicy does not fit: its `cov` is \(6, 2, 1, 1\)",
        ),
        (
            PI2(open_loop=True),
            lambda: MLPPolicy(horizon=6, state_dim=2, action_dim=1),
            r"algorithm.open_loop needs a policy with a `feedback` switch .*MLPPolicy does not fit: it has no feedback",
        ),
        (
            PI2(open_loop=True),
            lambda: LinearGaussianPolicy(horizon=6, state_dim=2, action_dim=1),
            "policy=linear_gaussian_open_loop",
        ),
    ],
)
def test_a_missing_capability_is_refused_at_assembly(algorithm, policy, match):
    with pytest.raises(ConfigError, match=match):
        check_compatible(task=_small_task(), policy=policy(), algorithm=algorithm)


def test_a_part_lacking_protocol_members_is_named():
    class HalfAlgorithm:
        num_samples = 10

        def init_state(self):
            return None

        def update(self, task, policy, trajectories, state):
            return state, {}

    task, policy = _small_task(), LinearGaussianPolicy.for_task(_small_task())
    with pytest.raises(
        ConfigError, match=r"algorithm: .*HalfAlgorithm lacks check_policy, check_task, rollouts_at"
    ):
        check_compatible(task=task, policy=policy, algorithm=HalfAlgorithm())

    class Whole(pt.algorithms.AlgorithmDefaults, HalfAlgorithm):
        pass

    check_compatible(task=task, policy=policy, algorithm=Whole())  # the defaults complete it
    with pytest.raises(
        ConfigError, match=r"task: builtins.object lacks action_dim, clip_command, dynamics"
    ):
        check_compatible(task=object(), policy=policy, algorithm=Whole())


def test_a_moved_policy_describes_where_it_is(tmp_path):
    policy = LinearGaussianPolicy(horizon=6, state_dim=2, action_dim=1).to(torch.float32)
    assert policy.constructor_arguments()["dtype"] == "float32"
    save_checkpoint(tmp_path / "checkpoint.pt", policy=policy, iteration=0)
    assert load_policy(tmp_path).cov.dtype == torch.float32


def test_a_dynamics_without_torque_limit_is_named():
    class Bare:
        state_dim, action_dim, dt = 2, 1, 0.1

        def step(self, t, x, u, generator=None):
            return x

    task = _small_task()
    task.dynamics = Bare()
    with pytest.raises(
        ConfigError, match=r"task.dynamics: .*Bare lacks torque_limit of the Dynamics"
    ):
        check_compatible(task=task, policy=LinearGaussianPolicy.for_task(task), algorithm=PIREPS())
