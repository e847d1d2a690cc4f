"""The dynamics against independent formulas (docs/algorithm.md §1, §5)."""

from __future__ import annotations

import math

import pytest
import torch

from pireps_torch.dynamics import Dynamics, LinearGaussianDynamics, NLinkPendulum

G = 9.81
TASK_DT = 0.066  # docs/algorithm.md §5


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """These tensors are tiny: on a small shared machine the OpenMP hand-off of each parallel
    op (sin/cos over 2048 elements, LAPACK) can stall for ~7 ms when another process holds
    the other core, which made this file take 95 s instead of 7 s. Restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_states(num: int, n: int, seed: int, speed: float = 2.0) -> torch.Tensor:
    g = generator(seed)
    q = (torch.rand(num, n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    qd = torch.randn(num, n, generator=g, dtype=torch.float64) * speed
    return torch.cat((q, qd), -1)


def hanging_down(num: int, n: int, seed: int) -> torch.Tensor:
    """x_0 of the swing-up tasks (docs/algorithm.md §5)."""
    g = generator(seed)
    x = torch.zeros(num, 2 * n, dtype=torch.float64)
    x[:, :n] = (torch.rand(num, n, generator=g, dtype=torch.float64) * 2 - 1) * 0.05
    x[:, 0] += math.pi
    x[:, n:] = (torch.rand(num, n, generator=g, dtype=torch.float64) * 2 - 1) * 0.1
    return x


def rollout(system: NLinkPendulum, x: torch.Tensor, torques: torch.Tensor) -> torch.Tensor:
    """States x_0 … x_T under torques (T, ..., m); returns (T + 1, ..., n)."""
    states = [x]
    for t, u in enumerate(torques):
        states.append(system.step(t, states[-1], u))
    return torch.stack(states)


# A chain with nothing uniform, for the exactness tests.
ODD = {
    "link_lengths": [0.8, 1.3, 0.6, 1.1],
    "link_masses": [1.2, 0.7, 1.5, 0.9],
    "com_fractions": [0.4, 0.65, 0.5, 0.3],
    "inertias": [0.05, 0.11, 0.03, 0.08],
    "friction": [0.02, 0.05, 0.01, 0.03],
}


def odd_chain(n: int, **kwargs) -> NLinkPendulum:
    params = {key: value[:n] for key, value in ODD.items()}
    return NLinkPendulum(num_links=n, dt=TASK_DT, **params, **kwargs)


# --------------------------------------------------------------------- 1. closed-form double link


def spong_double_pendulum(q, qd, tau):
    """Spong, Hutchinson & Vidyasagar's two-link planar arm in relative angles, for the ODD
    parameters, with the angles measured from the upright vertical: heights are cos, so the
    gravity terms are −sin. Plain floats, one state."""
    (l1, _), (m1, m2), (i1, i2), (f1, f2) = (
        ODD[key][:2] for key in ("link_lengths", "link_masses", "inertias", "friction")
    )
    lc1, lc2 = (
        fraction * length
        for fraction, length in zip(ODD["com_fractions"], ODD["link_lengths"][:2], strict=False)
    )
    q1, q2 = q
    qd1, qd2 = qd
    c2, s2 = math.cos(q2), math.sin(q2)
    d11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2
    d12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    d22 = m2 * lc2**2 + i2
    h = -m2 * l1 * lc2 * s2
    phi1 = -(m1 * lc1 + m2 * l1) * G * math.sin(q1) - m2 * lc2 * G * math.sin(q1 + q2)
    phi2 = -m2 * lc2 * G * math.sin(q1 + q2)
    bias = [2 * h * qd1 * qd2 + h * qd2**2 + phi1 + f1 * qd1, -h * qd1**2 + phi2 + f2 * qd2]
    det = d11 * d22 - d12**2
    rhs = [tau[0] - bias[0], tau[1] - bias[1]]
    qdd = [(d22 * rhs[0] - d12 * rhs[1]) / det, (d11 * rhs[1] - d12 * rhs[0]) / det]
    return [[d11, d12], [d12, d22]], bias, qdd


def test_double_link_matches_spong_closed_form():
    system = odd_chain(2)
    x = random_states(16, 2, seed=0)
    q, qd = x[:, :2], x[:, 2:]
    tau = torch.randn(16, 2, generator=generator(1), dtype=torch.float64) * 3
    reference = [
        spong_double_pendulum(*map(torch.Tensor.tolist, state))
        for state in zip(q, qd, tau, strict=True)
    ]
    for got, expected in zip(
        (system.mass_matrix(q), system.bias(q, qd), system.forward_dynamics(q, qd, tau)),
        zip(*reference, strict=True),
        strict=True,
    ):
        torch.testing.assert_close(
            got, torch.tensor(expected, dtype=torch.float64), rtol=0, atol=1e-10
        )


# --------------------------------------------------------------------- 2. Euler–Lagrange by autograd


def lagrangian_terms(system: NLinkPendulum, q: torch.Tensor, qd: torch.Tensor):
    """M, bias and energy of one state from the centre-of-mass positions, by torch.func."""
    n = system.num_links
    lengths, masses = system.link_lengths, system.link_masses
    com, inertias, friction = system.com_fractions * lengths, system.inertias, system.friction

    def centres(q):  # (n, 2), each link's centre of mass in (x, z)
        joint, theta, points = torch.zeros(2, dtype=q.dtype), q[0] * 0, []
        for i in range(n):
            theta = theta + q[i]
            direction = torch.stack((theta.sin(), theta.cos()))
            points.append(joint + com[i] * direction)
            joint = joint + lengths[i] * direction
        return torch.stack(points)

    def kinetic(q, qd):
        velocities = torch.func.jvp(centres, (q,), (qd,))[1]
        return (
            0.5 * (masses * velocities.square().sum(-1)).sum()
            + 0.5 * (inertias * qd.cumsum(0).square()).sum()
        )

    def potential(q):
        return G * (masses * centres(q)[:, 1]).sum()

    def lagrangian(q, qd):
        return kinetic(q, qd) - potential(q)

    mass = torch.func.hessian(kinetic, argnums=1)(q, qd)
    mixed = torch.func.jacfwd(torch.func.grad(lagrangian, argnums=1), argnums=0)(q, qd)
    # d/dt ∂L/∂q̇ − ∂L/∂q at q̈ = 0, plus the viscous friction
    bias = mixed @ qd - torch.func.grad(lagrangian, argnums=0)(q, qd) + friction * qd
    return mass, bias, kinetic(q, qd) + potential(q)


@pytest.mark.filterwarnings(
    "ignore:`torch.jit.script` is deprecated:DeprecationWarning"
)  # torch.func
@pytest.mark.parametrize("n", [1, 3, 4])
def test_chain_matches_euler_lagrange_by_autograd(n):
    system = odd_chain(n)
    x = random_states(6, n, seed=n)
    mass, bias, energy = (
        system.mass_matrix(x[:, :n]),
        system.bias(x[:, :n], x[:, n:]),
        system.energy(x),
    )
    for k in range(len(x)):
        ref_mass, ref_bias, ref_energy = lagrangian_terms(system, x[k, :n], x[k, n:])
        torch.testing.assert_close(mass[k], ref_mass, rtol=0, atol=1e-10)
        torch.testing.assert_close(bias[k], ref_bias, rtol=0, atol=1e-10)
        torch.testing.assert_close(energy[k], ref_energy, rtol=0, atol=1e-10)
    tau = torch.randn(6, n, generator=generator(7), dtype=torch.float64)
    qdd = system.forward_dynamics(x[:, :n], x[:, n:], tau)
    residual = (mass @ qdd[..., None]).squeeze(-1) + bias - tau
    assert residual.abs().max() < 1e-10


# --------------------------------------------------------------------- 3. position convention


def test_positions_pin_the_sign_of_rotation():
    system = NLinkPendulum(num_links=2, dt=TASK_DT)
    q = torch.tensor([[math.pi / 2, 0.0], [0.0, 0.0], [math.pi, 0.0]], dtype=torch.float64)
    positions = system.joint_positions(q)  # (3, 3, 2)
    assert positions.shape == (3, 3, 2)
    torch.testing.assert_close(positions[:, 0], torch.zeros(3, 2, dtype=torch.float64))
    tips = torch.tensor([[2.0, 0.0], [0.0, 2.0], [0.0, -2.0]], dtype=torch.float64)
    torch.testing.assert_close(positions[:, -1], tips, rtol=0, atol=1e-12)
    torch.testing.assert_close(positions[0, 1], torch.tensor([1.0, 0.0], dtype=torch.float64))
    # Upright is the top of the potential, hanging down the bottom.
    energies = system.energy(torch.cat((q, torch.zeros_like(q)), -1))
    assert energies[1] > energies[0] > energies[2]


# --------------------------------------------------------------------- 4. energy conservation


def relative_energy_drift(system: NLinkPendulum, x: torch.Tensor, steps: int) -> float:
    """max_t |E_t − E_0| over the potential-energy scale g Σ b_i of the chain (E_0 may be ~0)."""
    torques = torch.zeros(steps, *x.shape[:-1], system.num_links, dtype=x.dtype)
    energies = system.energy(rollout(system, x, torques))
    scale = system.energy(torch.zeros(system.state_dim, dtype=x.dtype))  # upright, at rest
    return ((energies - energies[0]).abs().max() / scale).item()


@pytest.mark.parametrize("n", [2, 4])
def test_energy_is_conserved_without_friction_and_torque(n):
    params = {key: value[:n] for key, value in ODD.items() if key != "friction"}
    fast = random_states(8, n, seed=10 + n)  # any angle, |q̇| ~ 2 rad/s: chaotic
    rk4 = NLinkPendulum(num_links=n, dt=0.02, integrator="rk4", substeps=40, **params)
    # Measured over 2 s at h = 0.5 ms: 5.4e-10 (n = 2), 3.3e-8 (n = 4).
    assert relative_energy_drift(rk4, fast, steps=100) < 1e-6
    # The default is first order and, with M depending on q, not symplectic in (q, q̇): it
    # loses energy in large, fast motions (released from rest at any angle, the median drift
    # over 2 s is 7% for n = 2 and 19% for n = 4, halving with each halving of h), so the
    # bounded-drift check is made on swings of ±0.5 rad about hanging down.
    swing = hanging_down(64, n, seed=12 + n)
    swing[:, :n] += (torch.rand(64, n, generator=generator(14), dtype=torch.float64) * 2 - 1) * 0.5
    default = NLinkPendulum(num_links=n, dt=TASK_DT, **params)
    # Measured over 2 s: 0.30% (n = 2), 0.92% (n = 4).
    assert relative_energy_drift(default, swing, steps=30) < 0.03


# --------------------------------------------------------------------- 5. default vs fine


@pytest.mark.parametrize("n, limit, bound_q, bound_qd", [(2, 10.0, 0.1, 0.6), (4, 20.0, 0.25, 3.0)])
def test_default_integrator_against_fine_rk4(n, limit, bound_q, bound_qd):
    task = {"num_links": n, "dt": TASK_DT, "friction": 0.025, "torque_limit": limit}
    x = hanging_down(32, n, seed=20 + n)
    torques = torch.randn(10, 32, n, generator=generator(30 + n), dtype=torch.float64) * 3
    # 200 RK4 substeps agree with 400 to 5e-10.
    reference = rollout(NLinkPendulum(**task, integrator="rk4", substeps=200), x, torques)

    def error(**integration) -> torch.Tensor:  # (11, 32, 2n)
        return (rollout(NLinkPendulum(**task, **integration), x, torques) - reference).abs()

    default = error()
    # Measured over 10 steps (0.66 s), worst of 32 rollouts: |Δq| 0.040 rad, |Δq̇| 0.26 rad/s
    # (n = 2); 0.11 rad, 1.5 rad/s (n = 4). RMS |Δq| 0.008 and 0.017 rad.
    assert default[..., :n].max() < bound_q and default[..., n:].max() < bound_qd
    # The integrators converge at their orders: 1 for semi-implicit Euler, 4 for RK4.
    halved = error(substeps=20)
    assert 1.7 < default.max() / halved.max() < 2.3
    assert (
        error(integrator="rk4", substeps=2).max() / error(integrator="rk4", substeps=4).max() > 10
    )


# --------------------------------------------------------------------- 6. no blow-up


@pytest.mark.parametrize("n, limit", [(2, 10.0), (4, 20.0)])
def test_random_torque_rollouts_stay_finite(n, limit):
    system = NLinkPendulum(num_links=n, dt=TASK_DT, friction=0.025, torque_limit=limit)
    x = hanging_down(800, n, seed=40 + n)
    g = generator(50 + n)
    top_speed = 0.0
    for t in range(70):
        x = system.step(t, x, torch.randn(800, n, generator=g, dtype=torch.float64) * 3)
        assert torch.isfinite(x).all()
        top_speed = max(top_speed, x[:, n:].abs().max().item())
    # Measured: 26 rad/s (n = 2) and 32 rad/s (n = 4).
    assert top_speed < 100


# --------------------------------------------------------------------- 7. saturation


def test_step_saturates_the_total_control():
    system = NLinkPendulum(num_links=3, dt=TASK_DT, torque_limit=[10.0, 5.0, 2.0])
    x = random_states(64, 3, seed=60)
    huge = torch.randn(64, 3, generator=generator(61), dtype=torch.float64) * 1e3
    clipped = torch.maximum(torch.minimum(huge, system.torque_limit), -system.torque_limit)
    torch.testing.assert_close(system.saturate(huge), clipped, rtol=0, atol=0)
    torch.testing.assert_close(system.step(0, x, huge), system.step(0, x, clipped), rtol=0, atol=0)
    free = NLinkPendulum(num_links=3, dt=TASK_DT)
    assert free.torque_limit is None and torch.equal(free.saturate(huge), huge)


# --------------------------------------------------------------------- 8. batching and dtypes


@pytest.mark.parametrize("n", [1, 2, 4])
@pytest.mark.parametrize("integrator", ["semi_implicit_euler", "rk4", "euler"])
def test_extra_leading_dims_equal_the_flattened_call(n, integrator):
    system = odd_chain(n, integrator=integrator, substeps=3)
    x = random_states(15, n, seed=70).reshape(3, 5, 2 * n)
    u = torch.randn(3, 5, n, generator=generator(71), dtype=torch.float64)
    batched = system.step(0, x, u)
    assert batched.shape == (3, 5, 2 * n)
    flat = system.step(0, x.reshape(15, 2 * n), u.reshape(15, n)).reshape(3, 5, 2 * n)
    torch.testing.assert_close(batched, flat, rtol=0, atol=1e-12)
    single = torch.stack([system.step(0, x[1, k], u[1, k]) for k in range(5)])
    torch.testing.assert_close(batched[1], single, rtol=0, atol=1e-12)
    # One control for the whole batch broadcasts.
    torch.testing.assert_close(
        system.step(0, x, u[0, 0]), system.step(0, x, u[0, 0].expand(3, 5, n)), rtol=0, atol=0
    )


@pytest.mark.parametrize("n", [2, 4])
def test_float32_follows_float64(n):
    x = hanging_down(100, n, seed=80)
    torques = torch.randn(10, 100, n, generator=generator(81), dtype=torch.float64) * 3
    task = {"num_links": n, "dt": TASK_DT, "friction": 0.025, "torque_limit": 10.0}
    double = rollout(NLinkPendulum(**task), x, torques)
    single = rollout(NLinkPendulum(**task, dtype=torch.float32), x.float(), torques.float())
    assert single.dtype == torch.float32
    assert (single.double() - double).abs().max() < 1e-3


def test_pendulum_is_a_dynamics():
    system = NLinkPendulum(num_links=4, dt=TASK_DT)
    assert isinstance(system, Dynamics)
    assert (system.state_dim, system.action_dim, system.dt) == (8, 4, TASK_DT)
    assert (system.num_links, system.substeps, system.integrator) == (4, 10, "semi_implicit_euler")


# --------------------------------------------------------------------- 9. linear-Gaussian


def test_linear_step_is_the_matrix_formula():
    g = generator(90)
    A, B, a = (torch.randn(*s, generator=g, dtype=torch.float64) for s in [(3, 3), (3, 2), (3,)])
    x, u = (
        torch.randn(4, 6, 3, generator=g, dtype=torch.float64),
        torch.randn(4, 6, 2, generator=g, dtype=torch.float64),
    )
    system = LinearGaussianDynamics(A=A, B=B, offset=a)
    assert isinstance(system, Dynamics) and system.horizon is None
    expected = torch.einsum("ij,...j->...i", A, x) + torch.einsum("ij,...j->...i", B, u) + a
    torch.testing.assert_close(system.step(5, x, u), expected, rtol=0, atol=1e-12)

    T = 4
    As = torch.randn(T, 3, 3, generator=g, dtype=torch.float64)
    Bs = torch.randn(T, 3, 2, generator=g, dtype=torch.float64)
    varying = LinearGaussianDynamics(A=As, B=Bs, offset=a)  # a constant offset beside varying A, B
    assert varying.horizon == T
    for t in range(T):
        expected = x @ As[t].T + u @ Bs[t].T + a
        torch.testing.assert_close(varying.step(t, x, u), expected, rtol=0, atol=1e-12)
    with pytest.raises(IndexError, match="t must be"):
        varying.step(T, x, u)


def test_double_integrator():
    system = LinearGaussianDynamics.double_integrator(dt=0.1)
    x = system.step(0, torch.tensor([1.0, 2.0], dtype=torch.float64), torch.tensor([3.0]))
    torch.testing.assert_close(x, torch.tensor([1.0 + 0.2 + 0.015, 2.3], dtype=torch.float64))
    assert system.double_integrator(dt=0.1, dtype=torch.float32).A.dtype == torch.float32


@pytest.mark.parametrize(
    "cov",
    [
        [[0.5, 0.2, 0.0], [0.2, 0.3, -0.1], [0.0, -0.1, 0.2]],  # positive definite
        [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.5]],  # singular: eigen square root
    ],
)
def test_linear_noise_has_the_requested_covariance(cov):
    cov = torch.tensor(cov, dtype=torch.float64)
    system = LinearGaussianDynamics(A=torch.eye(3), B=torch.zeros(3, 1), noise_cov=cov)
    factor = system.noise_factor
    torch.testing.assert_close(factor @ factor.T, cov, rtol=0, atol=1e-12)
    x = torch.zeros(200_000, 3, dtype=torch.float64)
    draws = system.step(0, x, torch.zeros(200_000, 1), generator=generator(91))
    # The standard error of a sample covariance entry over 200k draws is ~ 2e-3 here.
    torch.testing.assert_close(
        draws.mean(0), torch.zeros(3, dtype=torch.float64), rtol=0, atol=1e-2
    )
    torch.testing.assert_close(torch.cov(draws.T), cov, rtol=0, atol=1e-2)
    first = system.step(0, x[:10], torch.zeros(10, 1), generator=generator(92))
    again = system.step(0, x[:10], torch.zeros(10, 1), generator=generator(92))
    torch.testing.assert_close(again, first, rtol=0, atol=0)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"A": torch.ones(2, 3), "B": torch.ones(2, 1)}, "A"),
        ({"A": torch.eye(2), "B": torch.ones(3, 1)}, "B"),
        ({"A": torch.eye(2), "B": torch.ones(2)}, "B"),
        ({"A": torch.eye(2), "B": torch.ones(2, 1), "offset": torch.ones(3)}, "offset"),
        ({"A": torch.eye(2), "B": torch.ones(2, 1), "offset": torch.ones(4, 2, 1)}, "offset"),
        ({"A": torch.eye(2), "B": torch.ones(2, 1), "noise_cov": torch.eye(3)}, "noise_cov"),
        ({"A": torch.eye(2), "B": torch.ones(2, 1), "noise_cov": -torch.eye(2)}, "noise_cov"),
        (
            {
                "A": torch.eye(2),
                "B": torch.ones(2, 1),
                "noise_cov": torch.tensor([[1.0, 0.5], [0.0, 1.0]]),
            },
            "noise_cov",
        ),
        ({"A": torch.eye(2).expand(4, 2, 2), "B": torch.ones(5, 2, 1)}, "time-varying"),
        ({"A": torch.eye(2), "B": torch.ones(2, 1), "dt": 0.0}, "dt"),
    ],
)
def test_linear_bad_arguments_raise(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}" if name != "time-varying" else name):
        LinearGaussianDynamics(**kwargs)


# --------------------------------------------------------------------- 10. constructor checks


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"dt": -0.1}, "dt"),
        ({"dt": 0.0}, "dt"),
        ({"num_links": 0}, "num_links"),
        ({"num_links": 2.0}, "num_links"),
        ({"link_lengths": [1.0, 1.0, 1.0]}, "link_lengths"),
        ({"link_lengths": [1.0, -1.0]}, "link_lengths"),
        ({"link_masses": [1.0]}, "link_masses"),
        ({"com_fractions": 1.5}, "com_fractions"),
        ({"inertias": [0.1, 0.1, 0.1]}, "inertias"),
        ({"friction": -0.1}, "friction"),
        ({"torque_limit": [10.0]}, "torque_limit"),
        ({"torque_limit": 0.0}, "torque_limit"),
        ({"integrator": "leapfrog"}, "integrator"),
        ({"substeps": 0}, "substeps"),
        ({"gravity": float("nan")}, "gravity"),
        ({"dtype": torch.int64}, "dtype"),
    ],
)
def test_pendulum_bad_arguments_raise(kwargs, name):
    arguments = {"num_links": 2, "dt": TASK_DT} | kwargs
    with pytest.raises(ValueError, match=f"^{name} "):
        NLinkPendulum(**arguments)
