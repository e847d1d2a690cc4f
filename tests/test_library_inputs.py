"""Library calls with mismatched parts: each class of hostile input gets a message that
names the argument and what fits (docs/robustness.md, "Library calls").

One test per class: wrong counts N, steps t out of range, states of the wrong dtype,
device, shape or rank, a policy whose horizon or dimensions differ from the task's, data
for ``fit`` that is non-finite or whose weights are not normalised, devices this machine
lacks, dtypes the library does not compute in, swapped or wrong-typed parts.
"""

from __future__ import annotations

import pytest
import torch

import pireps_torch as pt
from pireps_torch.compatibility import check_compatible
from pireps_torch.evaluation import evaluate
from pireps_torch.policies import LinearGaussianPolicy, MixturePolicy, MLPPolicy
from pireps_torch.rollout import rollout
from pireps_torch.tasks.linear_quadratic import double_integrator
from pireps_torch.validation import ConfigError, is_finite

FAMILIES = (LinearGaussianPolicy, MLPPolicy, MixturePolicy)
T, N = 5, 4


@pytest.fixture(scope="module")
def task():
    return double_integrator(horizon=T)


@pytest.fixture(scope="module", params=FAMILIES, ids=lambda c: c.__name__)
def policy(request, task):
    return request.param.for_task(task)


def _fit_data(task, **change):
    kw = {"dtype": torch.float64}
    data = {
        "x": torch.randn(T, N, 2, generator=torch.Generator().manual_seed(0), **kw),
        "u_total": torch.randn(T, N, 1, generator=torch.Generator().manual_seed(1), **kw),
        "weights": torch.full((T, N), 1 / N, **kw),
        "noise_cov": task.noise_cov,
    }
    data.update(change)
    return data


@pytest.mark.parametrize(
    ("num_samples", "error", "message"),
    [
        (0, ValueError, "num_samples must be an integer >= 1, got 0"),
        (-3, ValueError, "num_samples must be an integer >= 1, got -3"),
        (2.5, TypeError, "num_samples must be an integer >= 1, got 2.5 (float)"),
        (8.0, TypeError, "got 8.0 (float)"),
        (True, TypeError, "got True (bool)"),
        ("8", TypeError, "got '8' (str)"),
        (torch.tensor(8), TypeError, "(Tensor)"),
    ],
)
def test_a_count_that_is_not_a_positive_integer_is_refused(task, num_samples, error, message):
    policy = LinearGaussianPolicy.for_task(task)
    for call in (
        lambda: rollout(task, policy, num_samples),
        lambda: evaluate(task, policy, num_samples),
        lambda: task.initial_state(num_samples),
    ):
        with pytest.raises(error, match=message.replace("(", r"\(").replace(")", r"\)")):
            call()


def test_a_numpy_integer_count_is_taken(task):
    np = pytest.importorskip("numpy")
    traj = rollout(task, LinearGaussianPolicy.for_task(task), np.int64(3))
    assert traj.num_samples == 3


@pytest.mark.parametrize(
    ("t", "error", "message"),
    [
        (-1, IndexError, r"t must be a step in 0 … 4 \(the policy's horizon is 5\), got -1"),
        (5, IndexError, "got 5"),
        (1.0, TypeError, r"t must be an integer step in 0 … 4, got 1.0 \(float\)"),
        (True, TypeError, r"got True \(bool\)"),
        (torch.tensor(2.0), TypeError, r"got tensor\(2.\)"),
        (torch.tensor([1, 2]), TypeError, "got tensor"),
    ],
)
@pytest.mark.parametrize("method", ["act", "mean", "sample"])
def test_a_step_out_of_range_or_not_an_integer_is_refused(policy, task, t, error, message, method):
    # A negative step used to read the steps from the end silently; a step ≥ T an IndexError
    # of the buffer; a float an index error of torch.
    x = task.initial_state(3)
    with pytest.raises(error, match=message):
        getattr(policy, method)(t, x)


def test_an_integer_tensor_step_is_taken(policy, task):
    x = task.initial_state(3)
    assert torch.equal(policy.act(torch.tensor(2), x), policy.act(2, x))


@pytest.mark.parametrize("method", ["act", "mean", "sample"])
def test_states_of_another_dtype_are_refused(policy, task, method):
    x = task.initial_state(3).float()
    with pytest.raises(
        TypeError,
        match=r"x is torch.float32 but the policy is torch.float64; convert it with x.to\(torch.float64\)",
    ):
        getattr(policy, method)(0, x)


@pytest.mark.parametrize(
    ("x", "error", "message"),
    [
        (
            torch.zeros(3, 4, dtype=torch.float64),
            ValueError,
            r"x must have shape \(…, 2\), got \(3, 4\)",
        ),
        (
            torch.tensor(1.0, dtype=torch.float64),
            ValueError,
            r"x must have shape \(…, 2\), got \(\)",
        ),
        ([0.0, 0.0], TypeError, "x must be a torch.Tensor, got list"),
        (
            torch.zeros(3, 2, device="meta", dtype=torch.float64),
            ValueError,
            "x is on meta but the policy is on cpu",
        ),
    ],
)
def test_states_of_another_shape_type_or_device_are_refused(policy, x, error, message):
    with pytest.raises(error, match=message):
        policy.act(0, x)


def test_all_step_densities_check_their_shapes(policy, task):
    kw = {"dtype": torch.float64}
    x, u = torch.zeros(T, 3, 2, **kw), torch.zeros(T, 3, 1, **kw)
    with pytest.raises(ValueError, match=r"x must have shape \(T=5, …, n=2\)"):
        policy.log_prob(torch.zeros(4, 3, 2, **kw), torch.zeros(4, 3, 1, **kw), task.noise_cov)
    with pytest.raises(ValueError, match=r"u_total must have shape \(5, 3, 1\).*got \(5, 4, 1\)"):
        policy.log_prob(x, torch.zeros(T, 4, 1, **kw), task.noise_cov)
    with pytest.raises(
        ValueError, match=r"noise_cov must have shape \(m, m\) = \(1, 1\), got \(2, 2\)"
    ):
        policy.log_prob(x, u, torch.eye(2, **kw))
    with pytest.raises(TypeError, match=r"u_total is torch.float32"):
        policy.log_prob(x, u.float(), task.noise_cov)


@pytest.mark.parametrize(
    ("policy_kwargs", "message"),
    [
        ({"horizon": 3}, r"policy.horizon=3 does not fit the task, whose horizon is 5"),
        ({"horizon": 9}, r"policy.horizon=9 does not fit the task, whose horizon is 5"),
        ({"state_dim": 3}, r"policy.state_dim=3 does not fit the task, whose state_dim is 2"),
        ({"action_dim": 2}, r"policy.action_dim=2 does not fit the task, whose action_dim is 1"),
        (
            {"dtype": "float32"},
            r"the policy is torch.float32 on cpu but the task is torch.float64 on cpu",
        ),
    ],
)
def test_a_policy_that_does_not_fit_the_task_is_refused_by_rollout(
    task, policy_kwargs, message, tmp_path
):
    kwargs = {"horizon": T, "state_dim": 2, "action_dim": 1, **policy_kwargs}
    policy = LinearGaussianPolicy(**kwargs)
    with pytest.raises(ValueError, match=message):
        rollout(task, policy, 8)
    with pytest.raises(ValueError, match=message):
        evaluate(task, policy, 8)
    with pytest.raises(ConfigError):  # the trainer's check says the same, as a setting
        check_compatible(task=task, policy=policy, algorithm=pt.PIREPS())
    with pytest.raises(ConfigError):
        pt.Trainer(
            task=task,
            policy=policy,
            algorithm=pt.PIREPS(num_samples=8),
            iterations=1,
            output_dir=tmp_path,
        )
    assert not any(tmp_path.iterdir()), "a refused run wrote something"


def test_for_task_refuses_a_size_that_contradicts_the_task_and_a_non_task(task):
    for family in FAMILIES:
        with pytest.raises(
            ValueError,
            match=r"horizon=3 does not fit the task, whose horizon is 5; for_task takes it",
        ):
            family.for_task(task, horizon=3)
        with pytest.raises(
            TypeError, match=r"for_task\(task\) needs a task .*; str has no horizon"
        ):
            family.for_task("double_integrator")


def test_swapped_or_wrong_parts_are_named(task):
    policy = LinearGaussianPolicy.for_task(task)
    with pytest.raises(
        TypeError,
        match=r"task must be a Task \(rollout\(task, policy, num_samples\)\); LinearGaussianPolicy has no dynamics",
    ):
        rollout(policy, task, 8)
    with pytest.raises(TypeError, match=r"generator must be a torch.Generator or None, got 0"):
        rollout(task, policy, 8, generator=0)
    with pytest.raises(TypeError, match=r"generator must be a torch.Generator or None, got 42"):
        task.initial_state(4, 42)
    with pytest.raises(TypeError, match="deterministic must be True or False, got 'yes'"):
        rollout(task, policy, 8, deterministic="yes")
    with pytest.raises(
        ConfigError, match=r"task: .*LinearGaussianPolicy lacks .*of the Task protocol"
    ):
        check_compatible(task=policy, policy=task, algorithm=pt.PIREPS())


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        (
            {"x": torch.full((T, N, 2), float("nan"), dtype=torch.float64)},
            ValueError,
            "x holds 40 NaN/Inf value",
        ),
        (
            {"u_total": torch.full((T, N, 1), float("inf"), dtype=torch.float64)},
            ValueError,
            "u_total holds 20 NaN/Inf",
        ),
        (
            {"weights": torch.full((T, N), float("nan"), dtype=torch.float64)},
            ValueError,
            "weights holds 20 NaN/Inf",
        ),
        (
            {"weights": torch.full((T, N), 2 / N, dtype=torch.float64)},
            ValueError,
            r"every row of weights \(one per step\) must sum to 1, got sums in \[2, 2\]; normalise them",
        ),
        (
            {"weights": torch.tensor([[1.5, -0.5, 0, 0]] * T, dtype=torch.float64)},
            ValueError,
            "weights must be >= 0",
        ),
        (
            {"weights": torch.ones(T, N, dtype=torch.int64)},
            TypeError,
            "weights must be a floating-point tensor",
        ),
        (
            {"weights": torch.full((T, N + 1), 1 / (N + 1), dtype=torch.float64)},
            ValueError,
            r"fit expects x, u_total, weights of shapes \(T=5, N, n=2\), \(T, N, m=1\), \(T, N\), got .*\(5, 5\)",
        ),
        ({"x": torch.zeros(T, 2, dtype=torch.float64)}, ValueError, r"fit expects .*got \(5, 2\)"),
        (
            {"noise_cov": torch.eye(2, dtype=torch.float64)},
            ValueError,
            r"noise_cov must have shape \(m, m\) = \(1, 1\)",
        ),
        ({"x": [[0.0]]}, TypeError, "x must be a torch.Tensor, got list"),
    ],
)
def test_fit_refuses_data_that_is_not_finite_or_not_normalised(task, change, error, message):
    for family in FAMILIES:
        policy = family.for_task(task)
        before = {k: v.clone() for k, v in policy.state_dict().items()}
        with pytest.raises(error, match=message):
            policy.fit(**_fit_data(task, **change))
        after = policy.state_dict()
        assert all(torch.equal(before[k], after[k]) for k in before), (
            "a refused fit changed the policy"
        )


def test_fit_takes_float32_data_and_weights_normalised_to_rounding(task):
    data = _fit_data(task)
    for family in FAMILIES:
        a, b = family.for_task(task), family.for_task(task)
        a.fit(**data)
        b.fit(data["x"], data["u_total"], data["weights"].float(), data["noise_cov"])
        assert torch.allclose(a.cov, b.cov, rtol=1e-5)


@pytest.mark.parametrize("device", ["cuda", "cuda:1", torch.device("meta"), "tpu", 3])
def test_a_device_this_machine_lacks_is_refused_by_name(device):
    if str(device).startswith("cuda") and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    message = (
        r"device='cuda(:1)?' but no CUDA device is available here \(torch .*\); use device=cpu"
        if str(device).startswith("cuda")
        else r"device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got"
    )
    for build in (
        lambda: pt.SwingUpTask(device=device),
        lambda: double_integrator(device=device),
        lambda: LinearGaussianPolicy(horizon=2, state_dim=2, action_dim=1, device=device),
        lambda: MLPPolicy(horizon=2, state_dim=2, action_dim=1, device=device),
        lambda: MixturePolicy(horizon=2, state_dim=2, action_dim=1, device=device),
    ):
        with pytest.raises(ConfigError, match=message):
            build()


@pytest.mark.parametrize(
    "dtype", [torch.float16, torch.bfloat16, torch.int64, "float16", "double", None]
)
def test_a_dtype_the_library_does_not_compute_in_is_refused(dtype):
    message = r"dtype must be one of \['float32', 'float64'\], got"
    for build in (
        lambda: pt.SwingUpTask(dtype=dtype),
        lambda: double_integrator(dtype=dtype),
        lambda: LinearGaussianPolicy(horizon=2, state_dim=2, action_dim=1, dtype=dtype),
        lambda: MixturePolicy(horizon=2, state_dim=2, action_dim=1, dtype=dtype),
    ):
        with pytest.raises(ConfigError, match=message):
            build()


def test_task_calls_refuse_states_of_another_shape_or_dtype(task):
    swing = pt.SwingUpTask()
    kw = {"dtype": torch.float64}
    with pytest.raises(ValueError, match=r"states must have shape \(…, …, 4\), got \(71, 3, 6\)"):
        swing.reward(torch.zeros(71, 3, 6, **kw))  # used to reward the first 2 of 3 joints silently
    with pytest.raises(
        ValueError,
        match=r"states must have shape \(T\+1=6, N, n=2\) \(x_0 … x_T of N rollouts\), got \(4, 3, 2\)",
    ):
        task.reward(torch.zeros(4, 3, 2, **kw))
    with pytest.raises(ValueError, match=r"got \(3, 2\)"):
        task.reward(torch.zeros(3, 2, **kw))  # used to zero the first sample's reward silently
    with pytest.raises(TypeError, match=r"states is torch.float32 but the task is torch.float64"):
        task.reward(torch.zeros(T + 1, 3, 2))
    with pytest.raises(
        TypeError, match=r"trajectories.states must be a torch.Tensor, got NoneType"
    ):
        task.metrics(torch.zeros(T + 1, 3, 2, **kw))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"A": [[1, 0, 0], [0, 1, 0]]}, r"A must be a square \(n, n\) matrix, got shape \(2, 3\)"),
        ({"B": [[0], [1], [2]]}, r"B must have shape \(n=2, m\) \(n the size of A\), got \(3, 1\)"),
        ({"A": [[1, float("nan")], [0, 1]]}, "A must be finite"),
    ],
)
def test_a_linear_quadratic_task_checks_its_matrices(kwargs, message):
    arguments = {
        "A": [[1, 0], [0, 1]],
        "B": [[0], [1]],
        "state_cost": [[1, 0], [0, 1]],
        "horizon": 3,
        "dt": 0.1,
        "noise_std": 0.1,
        **kwargs,
    }
    with pytest.raises(ConfigError, match=message):
        pt.LinearQuadraticTask(**arguments)


def test_a_policy_constructor_refuses_a_nan_setting():
    with pytest.raises(ConfigError, match="ridge must be a finite number >= 0, got nan"):
        LinearGaussianPolicy(horizon=2, state_dim=2, action_dim=1, ridge=float("nan"))
    with pytest.raises(ConfigError, match="init_std must be a finite number > 0, got nan"):
        MLPPolicy(horizon=2, state_dim=2, action_dim=1, init_std=float("nan"))


def test_a_task_whose_own_calls_return_the_wrong_shape_is_named(task):
    class Short:  # a task of one's own whose initial_state forgets the batch
        def __getattr__(self, name):
            return getattr(task, name)

        def initial_state(self, num_samples, generator=None):
            return task.initial_state(num_samples, generator)[0]

    with pytest.raises(
        ValueError,
        match=r"task.initial_state\(8\) must return shape \(N, n\) = \(8, 2\), got \(2,\)",
    ):
        rollout(Short(), LinearGaussianPolicy.for_task(task), 8)


def test_the_checks_leave_the_numbers_unchanged(task):
    # The checks read attributes only: a seeded rollout and fit give what the unchecked
    # arithmetic gives (k_t + K_t x computed by hand).
    policy = LinearGaussianPolicy.for_task(task)
    policy.fit(**_fit_data(task))
    x = task.initial_state(3, torch.Generator().manual_seed(0))
    assert torch.equal(policy.act(2, x), policy.offset[2] + x @ policy.gain[2].T)
    a = rollout(task, policy, 16, generator=torch.Generator().manual_seed(3))
    b = rollout(task, policy, 16, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.states, b.states) and torch.equal(a.log_ratio, b.log_ratio)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16, torch.complex128])
def test_is_finite_agrees_with_the_entrywise_check(dtype):
    # One sum decides unless it is not finite: then the entries decide, so finite entries
    # whose sum overflows are still finite and a NaN or Inf anywhere is always found.
    big = torch.finfo(torch.float64 if dtype.is_complex else dtype).max
    cases = {
        "finite": torch.randn(7, 30, 3, generator=torch.Generator().manual_seed(0)),
        "sum overflows": torch.full((4,), big / 2, dtype=dtype),
        "nan": torch.tensor([1.0, float("nan"), 2.0]),
        "inf": torch.tensor([1.0, float("inf")]),
        "-inf": torch.tensor([float("-inf"), 1.0]),
        "inf and -inf": torch.tensor([float("inf"), float("-inf")]),
        "empty": torch.empty(0, 3),
    }
    assert not torch.isfinite(cases["sum overflows"].sum())  # the entrywise path is taken
    for name, value in cases.items():
        value = value.to(dtype)
        assert is_finite(value) == bool(torch.isfinite(value).all()), name
    assert not is_finite(torch.tensor([0.0, float("nan")], requires_grad=True))
    assert is_finite(torch.arange(5)) and is_finite(torch.ones(3, dtype=torch.bool))
