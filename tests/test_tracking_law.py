"""The tracking law and the nominal-trajectory starts of pireps_torch/algorithms/ilqr.py:
`tracking_law` is the finite-horizon Riccati solution on a linear system, `ILQR.solve` from a
given nominal reaches the same optimum as from zero controls, `tracking_policy` and
`ilqr_policy` read nominal files and refuse bad ones."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from helpers import coupled_oscillators

from pireps_torch.algorithms.ilqr import (
    ILQR,
    ilqr_policy,
    load_trajectory,
    tracking_law,
    tracking_policy,
)

WEIGHT = [3.0, 1.0, 0.5, 0.2]


def _task():
    return coupled_oscillators()


def _riccati(task, q: torch.Tensor) -> torch.Tensor:
    """Finite-horizon LQR gains with P_T = Q, K_t = −(R + BᵀPB)⁻¹BᵀPA, R = λΣ_ε⁻¹."""
    a, b = task.A, task.B
    r = task.temperature * torch.linalg.inv(task.noise_cov)
    p, gains = q.clone(), []
    for _ in range(task.horizon):
        k = -torch.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        gains.append(k)
        p = q + a.T @ p @ (a + b @ k)
    return torch.stack(gains[::-1])


def _nominal(task, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    states = torch.randn(task.horizon + 1, 4, generator=gen, dtype=torch.float64)
    controls = torch.randn(task.horizon, 2, generator=gen, dtype=torch.float64)
    return states, controls


def test_tracking_law_is_the_riccati_solution_of_a_linear_system():
    task = _task()
    gain = _riccati(task, torch.diag(torch.tensor(WEIGHT, dtype=torch.float64)))
    states, controls = _nominal(task)  # a linear system has the same A, B everywhere
    offset, law = tracking_law(task, states, controls, state_weight=WEIGHT)
    assert torch.allclose(law, gain, rtol=1e-10, atol=1e-12)
    expected = controls - torch.einsum("tmn,tn->tm", gain, states[:-1])
    assert torch.allclose(offset, expected, rtol=1e-10, atol=1e-12)


def test_tracking_law_refuses_bad_input():
    task = _task()
    states, controls = _nominal(task)
    with pytest.raises(ValueError, match="state_weight must be 4 finite numbers"):
        tracking_law(task, states, controls, state_weight=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="state_weight must be 4 finite numbers"):
        tracking_law(task, states, controls, state_weight=[1.0, -1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"states .* and controls"):
        tracking_law(task, states[:-1], controls, state_weight=WEIGHT)
    bad = states.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="must be finite"):
        tracking_law(task, bad, controls, state_weight=WEIGHT)


def test_ilqr_from_a_given_nominal_reaches_the_lqr_optimum():
    task = coupled_oscillators()
    gain, _ = task.riccati()
    states, controls = _nominal(task)  # does not even start at x̄_0
    solution = ILQR(iterations=5).solve(task, initial_controls=controls, initial_states=states)
    reference = ILQR(iterations=5).solve(task)
    assert torch.allclose(solution.gain, gain, rtol=1e-9, atol=1e-9)
    assert torch.allclose(solution.states, reference.states, rtol=1e-8, atol=1e-9)
    assert torch.allclose(solution.states[0], ILQR().mean_initial_state(task).double())
    assert solution.costs[-1] == pytest.approx(reference.costs[-1], rel=1e-10)


def test_ilqr_initial_states_are_checked():
    task = coupled_oscillators()
    states, controls = _nominal(task)
    with pytest.raises(ValueError, match="needs the initial_controls"):
        ILQR().solve(task, initial_states=states)
    with pytest.raises(ValueError, match=r"initial_states must be a tensor of shape \(T\+1=21"):
        ILQR().solve(task, initial_controls=controls, initial_states=states[:-1])


def test_policies_from_nominal_files(tmp_path):
    task = _task()
    states, controls = _nominal(task)
    path = tmp_path / "nominal.pt"
    torch.save({"states": states, "controls": controls}, path)
    loaded = load_trajectory(str(path))
    assert torch.equal(loaded[0], states) and torch.equal(loaded[1], controls)
    dims = {"horizon": task.horizon, "state_dim": 4, "action_dim": 2}
    policy = tracking_policy(task=task, trajectory=str(path), state_weight=WEIGHT, **dims)
    offset, gain = tracking_law(task, states, controls, state_weight=WEIGHT)
    assert torch.allclose(policy.gain, gain) and torch.allclose(policy.offset, offset)
    # a longer nominal: the law of its first T steps
    longer = tmp_path / "longer.pt"
    extra = _nominal(task, seed=1)
    torch.save(
        {
            "states": torch.cat((states, extra[0][:3])),
            "controls": torch.cat((controls, extra[1][:3])),
        },
        longer,
    )
    policy = tracking_policy(task=task, trajectory=str(longer), state_weight=WEIGHT, **dims)
    assert policy.gain.shape == (task.horizon, 2, 4)
    short = tmp_path / "short.pt"
    torch.save({"states": states[:5], "controls": controls[:4]}, short)
    with pytest.raises(ValueError, match="expected at least T = 20 controls"):
        tracking_policy(task=task, trajectory=str(short), state_weight=WEIGHT, **dims)
    wrong = tmp_path / "wrong.pt"
    torch.save({"states": states}, wrong)
    with pytest.raises(ValueError, match="must hold a dict with tensors 'states'"):
        load_trajectory(str(wrong))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_trajectory(str(tmp_path / "missing.pt"))
    # the iLQR policy from a nominal file: the LQR law of the linear task
    policy = ilqr_policy(task=task, solver=ILQR(iterations=5), initial_trajectory=str(path), **dims)
    assert torch.allclose(policy.gain, task.riccati()[0], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match=r"model\.horizon=10 does not fit the task"):
        ilqr_policy(task=task, model=SimpleNamespace(horizon=10, state_dim=4, action_dim=2), **dims)
