"""MuJoCo reference for the benchmark: the n-link swing-up chain as MJCF, rolled out with
`mujoco.rollout` on the same discrete map as `NLinkPendulum`'s default integrator.

The same map means: MuJoCo's "Euler" integrator is semi-implicit (q̇ ← q̇ + h q̈, then
q ← q + h q̇), and with ``<flag eulerdamp="disable"/>`` the joint damping is explicit, as our
friction term is; the timestep is dt / substeps and each control is held for ``substeps``
MuJoCo steps; the inertias are set explicitly (uniform rods, m l²/12 about the centre of mass,
so no geometry contributes mass); contacts are off. Joint i is a hinge about +y at the end of
link i−1, q = 0 is all links pointing up (+z), as docs/algorithm.md §1. Motors saturate ũ at
``ctrlrange``, as our ``torque_limit``.

Only `tools/bench.py` uses this module; the library never imports mujoco.
"""

from __future__ import annotations

import numpy as np


def chain_mjcf(
    *,
    num_links: int,
    dt: float,
    substeps: int = 10,
    link_length: float = 1.0,
    link_mass: float = 1.0,
    friction: float = 0.025,
    torque_limit: float = 10.0,
    gravity: float = 9.81,
) -> str:
    """The MJCF text of a planar chain of uniform rods, hinges about +y, all links up at q = 0."""
    rod = link_mass * link_length**2 / 12.0
    body = ""
    for i in reversed(range(num_links)):
        pos = "0 0 0" if i == 0 else f"0 0 {link_length!r}"
        body = (
            f'<body name="link{i}" pos="{pos}">'
            f'<joint name="joint{i}" type="hinge" axis="0 1 0" damping="{friction!r}"/>'
            f'<inertial pos="0 0 {link_length / 2!r}" mass="{link_mass!r}" '
            f'diaginertia="{rod!r} {rod!r} 1e-9"/>'
            f"{body}</body>"
        )
    motors = "".join(
        f'<motor joint="joint{i}" gear="1" ctrllimited="true" '
        f'ctrlrange="{-torque_limit!r} {torque_limit!r}"/>'
        for i in range(num_links)
    )
    return (
        '<mujoco model="chain">'
        f'<option timestep="{dt / substeps!r}" integrator="Euler" gravity="0 0 {-gravity!r}">'
        '<flag eulerdamp="disable" contact="disable"/></option>'
        f"<worldbody>{body}</worldbody><actuator>{motors}</actuator></mujoco>"
    )


class MujocoChain:
    """`mujoco.rollout` of the chain from given initial states under given controls.

    Args:
        num_links, dt, substeps, link_length, link_mass, friction, torque_limit: as the task.
        nthread: MuJoCo rollout threads (one MjData each).
    """

    def __init__(self, *, num_links: int, dt: float, substeps: int = 10, nthread: int = 2, **kw):
        import mujoco
        from mujoco import rollout

        self._mujoco, self._rollout = mujoco, rollout
        self.num_links, self.substeps = num_links, substeps
        self.model = mujoco.MjModel.from_xml_string(
            chain_mjcf(num_links=num_links, dt=dt, substeps=substeps, **kw)
        )
        self.data = [mujoco.MjData(self.model) for _ in range(nthread)]
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nstate = mujoco.mj_stateSize(self.model, self.spec)

    def initial_states(self, x0: np.ndarray) -> np.ndarray:
        """Our x_0 (N, 2n) as MuJoCo full-physics states (N, nstate): time 0, qpos, qvel."""
        n = self.num_links
        state = np.zeros((x0.shape[0], self.nstate))
        state[:, 1 : 1 + n] = x0[:, :n]
        state[:, 1 + n : 1 + 2 * n] = x0[:, n:]
        return state

    def controls(self, u: np.ndarray) -> np.ndarray:
        """Our controls (T, N, n) as MuJoCo's per-substep controls (N, T·substeps, n)."""
        return np.ascontiguousarray(np.repeat(u.transpose(1, 0, 2), self.substeps, axis=1))

    def run(self, initial_state: np.ndarray, control: np.ndarray) -> np.ndarray:
        """One `mujoco.rollout` call; returns its raw state array (N, T·substeps, nstate)."""
        state, _ = self._rollout.rollout(self.model, self.data, initial_state, control)
        return state

    def states(self, raw: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """The raw states at the control steps as our (T+1, N, 2n), x_0 first."""
        n = self.num_links
        at_steps = raw[:, self.substeps - 1 :: self.substeps, 1 : 1 + 2 * n]  # (N, T, 2n)
        return np.concatenate((x0[None], at_steps.transpose(1, 0, 2)), axis=0)
