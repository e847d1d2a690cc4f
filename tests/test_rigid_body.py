"""The torch-native rigid-body dynamics against MuJoCo, the analytic n-link chain and URDF.

MuJoCo's mj_forward gives the reference accelerations (contacts and joint limits disabled:
the torch-native dynamics model neither); agreement is asserted to 1e-10 relative in float64.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pireps_torch.dynamics import Dynamics, NLinkPendulum
from pireps_torch.dynamics.rigid_body import RigidBodyDynamics, load_model

TOLERANCE = 1e-10
LENGTHS, MASSES = (1.0, 0.8, 1.2, 0.7), (1.0, 1.5, 0.7, 1.1)
FRACTIONS, INERTIAS, FRICTION = (
    (0.5, 0.4, 0.6, 0.45),
    (0.09, 0.07, 0.1, 0.05),
    (0.025, 0.05, 0.1, 0.0),
)
LIMIT = 5.0


def _relative_error(actual: np.ndarray, expected: np.ndarray) -> float:
    """Worst over states of max |a − e| / max |e| (per state)."""
    scale = np.abs(expected).max(-1).clip(min=1e-300)
    return float((np.abs(actual - expected).max(-1) / scale).max())


def chain_mjcf(num_links: int, substeps: int = 10, dt: float = 0.066) -> str:
    """The n-link chain of `NLinkPendulum` (docs/algorithm.md §1) as MJCF: relative hinge angles
    about +y, all links up (+z) at q = 0, explicit inertias, damping = friction, motors
    clipped at ±LIMIT; MuJoCo's Euler integrator without eulerdamp is semi-implicit Euler."""
    body = ""
    for i in reversed(range(num_links)):
        pos = "0 0 0" if i == 0 else f"0 0 {LENGTHS[i - 1]!r}"
        inertia = INERTIAS[i]
        body = (
            f'<body name="link{i}" pos="{pos}">'
            f'<joint name="joint{i}" type="hinge" axis="0 1 0" damping="{FRICTION[i]!r}"/>'
            f'<inertial pos="0 0 {FRACTIONS[i] * LENGTHS[i]!r}" mass="{MASSES[i]!r}" '
            f'diaginertia="{inertia!r} {inertia!r} {inertia!r}"/>{body}</body>'
        )
    motors = "".join(
        f'<motor joint="joint{i}" ctrllimited="true" ctrlrange="{-LIMIT} {LIMIT}"/>'
        for i in range(num_links)
    )
    return (
        f'<mujoco model="chain"><option timestep="{dt / substeps!r}" integrator="Euler">'
        '<flag eulerdamp="disable" contact="disable"/></option>'
        f"<worldbody>{body}</worldbody><actuator>{motors}</actuator></mujoco>"
    )


def _pendulum(num_links: int) -> NLinkPendulum:
    return NLinkPendulum(
        num_links=num_links, dt=0.066, link_lengths=LENGTHS[:num_links],
        link_masses=MASSES[:num_links], com_fractions=FRACTIONS[:num_links],
        inertias=INERTIAS[:num_links], friction=FRICTION[:num_links], torque_limit=LIMIT,
    )  # fmt: skip


def _states(dynamics: RigidBodyDynamics, num: int, seed: int = 0):
    """Random q, q̇ and controls beyond the ctrl ranges (to exercise the clip), float64."""
    g = torch.Generator().manual_seed(seed)
    n, k = dynamics.num_joints, dynamics.action_dim
    q = (torch.rand(num, n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    qd = 3.0 * torch.randn(num, n, generator=g, dtype=torch.float64)
    span = dynamics.model.ctrl_range.clamp(-5.0, 5.0)
    u = span[:, 0] + (span[:, 1] - span[:, 0]) * (
        1.5 * torch.rand(num, k, generator=g, dtype=torch.float64) - 0.25
    )
    return q, qd, u


def _mujoco_qacc(mujoco, path: str, q, qd, u, gravity=None, applied=None) -> np.ndarray:
    """mj_forward's qacc at each state, contacts and joint limits disabled."""
    m = mujoco.MjModel.from_xml_path(path)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(
        mujoco.mjtDisableBit.mjDSBL_LIMIT
    )
    if gravity is not None:
        m.opt.gravity[:] = gravity
    d = mujoco.MjData(m)
    out = np.zeros((q.shape[0], m.nv))
    for b in range(q.shape[0]):
        d.qpos[:], d.qvel[:] = q[b].numpy(), qd[b].numpy()
        if m.nu:
            d.ctrl[:] = u[b].numpy()
        if applied is not None:
            d.qfrc_applied[:] = applied[b].numpy()
        mujoco.mj_forward(m, d)
        out[b] = d.qacc
    return out


@pytest.fixture(scope="module")
def mujoco():
    return pytest.importorskip("mujoco")


def _write(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# ----------------------------------------------------------------------------- the n-link chain


@pytest.mark.parametrize("num_links", [2, 4])
def test_chain_matches_mujoco_and_the_analytic_pendulum(mujoco, tmp_path, num_links):
    path = _write(tmp_path, "chain.xml", chain_mjcf(num_links))
    dynamics = RigidBodyDynamics(path=path, dt=0.066)
    q, qd, u = _states(dynamics, 64)
    ours = dynamics.forward_dynamics(q, qd, u)
    assert ours.dtype == torch.float64 and ours.shape == (64, num_links)
    assert _relative_error(ours.numpy(), _mujoco_qacc(mujoco, path, q, qd, u)) < TOLERANCE
    # The same relative angles as docs/algorithm.md §1: q̈ equals NLinkPendulum's for sat(ũ).
    pendulum = _pendulum(num_links)
    analytic = pendulum.forward_dynamics(q, qd, pendulum.saturate(u))
    assert _relative_error(ours.numpy(), analytic.numpy()) < TOLERANCE
    # and one control step (10 semi-implicit Euler substeps) is the same map.
    x = torch.cat((q, qd), -1)
    assert torch.allclose(dynamics.step(0, x, u), pendulum.step(0, x, u), rtol=1e-10, atol=1e-10)


def test_chain_step_matches_mujoco_steps(mujoco, tmp_path):
    path = _write(tmp_path, "chain.xml", chain_mjcf(2))
    dynamics = RigidBodyDynamics(path=path, dt=0.066)
    q, qd, u = _states(dynamics, 4)
    m = mujoco.MjModel.from_xml_path(path)
    d = mujoco.MjData(m)
    x_next = dynamics.step(0, torch.cat((q, qd), -1), u)
    for b in range(4):
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[b].numpy(), qd[b].numpy(), u[b].numpy()
        for _ in range(dynamics.substeps):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(
            x_next[b].numpy(), np.concatenate((d.qpos, d.qvel)), rtol=1e-10, atol=1e-10
        )


# ----------------------------------------------------------------------------- a 7-DoF arm


@pytest.fixture(scope="module")
def pusher():
    """Gymnasium's Pusher: a 7-DoF arm (hinges with damping, armature, geom-derived inertias,
    bodies with no joint welded between them) plus two bodies on two slides each."""
    gymnasium = pytest.importorskip("gymnasium")
    path = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "pusher_v5.xml"
    if not path.is_file():
        pytest.skip(f"{path} is not in this gymnasium")
    return str(path)


def test_seven_dof_arm_matches_mujoco(mujoco, pusher):
    gravity = (0.4, -0.3, -9.81)  # the file has none; a tilted gravity exercises every joint
    dynamics = RigidBodyDynamics(path=pusher, dt=0.05, gravity=gravity)
    assert dynamics.num_joints == 11 and dynamics.action_dim == 7
    assert set(dynamics.model.joint_type) == {"hinge", "slide"}
    q, qd, u = _states(dynamics, 64)
    expected = _mujoco_qacc(mujoco, pusher, q, qd, u, gravity=gravity)
    assert _relative_error(dynamics.forward_dynamics(q, qd, u).numpy(), expected) < TOLERANCE


def test_affine_actuators_springs_and_joint_references(mujoco, tmp_path):
    """Position and velocity servos (affine bias), forcerange, stiffness, joint ref, armature,
    multiple joints on one body and an off-centre anchor, against mj_forward."""
    text = """<mujoco><option gravity="0.5 0.2 -9.81"/><worldbody>
      <body pos="0.1 0.2 0.3" euler="0.3 -0.2 0.5">
        <joint name="a" type="hinge" axis="1 1 0" pos="0.05 0 0.1" ref="0.3" stiffness="2"
               springref="0.1" damping="0.2" armature="0.01"/>
        <joint name="b" type="slide" axis="0 0.3 1" pos="0 0.1 0" ref="-0.1" damping="0.5"/>
        <joint name="c" type="hinge" axis="0 0 1" pos="0.02 0.03 0"/>
        <geom type="box" size="0.1 0.05 0.2" pos="0.1 0 0" euler="0.1 0.2 0.3" density="800"/>
        <body pos="0 0.3 0" quat="0.9 0.1 0.3 0.2">
          <joint name="d" type="hinge" axis="0 1 0" pos="0 0 -0.05"/>
          <geom type="capsule" fromto="0 0 0 0.3 0.1 0" size="0.04"/>
        </body></body></worldbody>
      <actuator><position joint="a" kp="20" ctrlrange="-1 1"/><velocity joint="b" kv="3"/>
        <motor joint="c" gear="2.5" forcerange="-0.4 0.4" forcelimited="true"/>
        <motor joint="d" gear="-1.5" ctrlrange="-2 2"/></actuator></mujoco>"""
    path = _write(tmp_path, "servo.xml", text)
    dynamics = RigidBodyDynamics(path=path, dt=0.05)
    q, qd, u = _states(dynamics, 64, seed=1)
    assert (
        _relative_error(
            dynamics.forward_dynamics(q, qd, u).numpy(), _mujoco_qacc(mujoco, path, q, qd, u)
        )
        < TOLERANCE
    )


# ----------------------------------------------------------------------------- URDF


URDF = """<robot name="chain">
  <link name="base"><inertial><mass value="5"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.5" rpy="0.1 -0.2 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="4" velocity="3"/><dynamics damping="0.1"/></joint>
  <link name="upper"><inertial><origin xyz="0.05 0.01 0.3" rpy="0.2 0.1 -0.3"/><mass value="1.2"/>
    <inertia ixx="0.03" ixy="0.002" ixz="-0.001" iyy="0.025" iyz="0.003" izz="0.01"/></inertial></link>
  <joint name="weld" type="fixed"><parent link="upper"/><child link="bracket"/>
    <origin xyz="0 0 0.6" rpy="0 0.4 0"/></joint>
  <link name="bracket"><inertial><origin xyz="0.02 0 0.03"/><mass value="0.3"/>
    <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.0015"/></inertial></link>
  <joint name="slider" type="prismatic"><parent link="bracket"/><child link="carriage"/>
    <origin xyz="0.1 0 0"/><axis xyz="1 0 0.5"/><limit lower="-1" upper="1" effort="10" velocity="1"/>
    <dynamics damping="0.3"/></joint>
  <link name="carriage"><inertial><origin xyz="0 0.02 0"/><mass value="0.5"/>
    <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.002"/></inertial></link>
  <joint name="wrist" type="continuous"><parent link="carriage"/><child link="hand"/>
    <origin xyz="0 0.1 0" rpy="-0.5 0 0.2"/><axis xyz="0 0 1"/></joint>
  <link name="hand"><inertial><origin xyz="0 0 0.05"/><mass value="0.4"/>
    <inertia ixx="0.001" ixy="0.0001" ixz="0" iyy="0.0015" iyz="0" izz="0.0008"/></inertial></link>
</robot>"""


def _rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's rpy: Rz(yaw) Ry(pitch) Rx(roll)."""
    c, s = np.cos([roll, pitch, yaw]), np.sin([roll, pitch, yaw])
    rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
    ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
    rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
    return rz @ ry @ rx


def _upper_inertia() -> str:
    """The upper link's inertia rotated from its inertial frame (rpy 0.2 0.1 −0.3) into the
    link frame, as MJCF's fullinertia (ixx iyy izz ixy ixz iyz)."""
    inertia = np.array([[0.03, 0.002, -0.001], [0.002, 0.025, 0.003], [-0.001, 0.003, 0.01]])
    r = _rpy(0.2, 0.1, -0.3)
    i = r @ inertia @ r.T
    return " ".join(repr(float(v)) for v in (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]))


# The same robot written as MJCF: rpy as fixed-axis XYZ Euler angles, fullinertia as
# (ixx iyy izz ixy ixz iyz); the fixed joint is a child body without a joint.
URDF_TWIN = """<mujoco><compiler angle="radian" eulerseq="XYZ"/><worldbody>
  <body name="base"><inertial pos="0 0 0" mass="5" diaginertia="1 1 1"/>
  <body name="upper" pos="0 0 0.5" euler="0.1 -0.2 0.3">
    <joint name="shoulder" axis="0 1 0" damping="0.1"/>
    <inertial pos="0.05 0.01 0.3" mass="1.2" fullinertia="UPPER"/>
    <body name="bracket" pos="0 0 0.6" euler="0 0.4 0">
      <inertial pos="0.02 0 0.03" mass="0.3" diaginertia="0.002 0.001 0.0015"/>
      <body name="carriage" pos="0.1 0 0">
        <joint name="slider" type="slide" axis="1 0 0.5" damping="0.3"/>
        <inertial pos="0 0.02 0" mass="0.5" diaginertia="0.004 0.003 0.002"/>
        <body name="hand" pos="0 0.1 0" euler="-0.5 0 0.2">
          <joint name="wrist" axis="0 0 1"/>
          <inertial pos="0 0 0.05" mass="0.4" fullinertia="0.001 0.0015 0.0008 0.0001 0 0"/>
  </body></body></body></body></body></worldbody>
  <actuator><motor joint="shoulder" ctrllimited="true" ctrlrange="-4 4"/>
    <motor joint="slider" ctrllimited="true" ctrlrange="-10 10"/><motor joint="wrist"/></actuator>
</mujoco>""".replace("UPPER", _upper_inertia())


def test_urdf_equals_its_mjcf_twin_and_mujoco(mujoco, tmp_path):
    urdf = RigidBodyDynamics(path=_write(tmp_path, "chain.urdf", URDF), dt=0.05)
    twin_path = _write(tmp_path, "twin.xml", URDF_TWIN)
    twin = RigidBodyDynamics(path=twin_path, dt=0.05)
    assert urdf.model.joint_names == twin.model.joint_names == ("shoulder", "slider", "wrist")
    assert urdf.model.joint_type == ("hinge", "slide", "hinge")
    assert urdf.model.ctrl_range.tolist() == [[-4, 4], [-10, 10], [-math.inf, math.inf]]
    q, qd, u = _states(urdf, 64, seed=2)
    ours = urdf.forward_dynamics(q, qd, u).numpy()
    assert _relative_error(ours, twin.forward_dynamics(q, qd, u).numpy()) < TOLERANCE
    assert _relative_error(ours, _mujoco_qacc(mujoco, twin_path, q, qd, u)) < TOLERANCE
    # MuJoCo's own URDF import (no actuators there: the clipped controls as applied forces).
    applied = torch.minimum(
        torch.maximum(u, urdf.model.ctrl_range[:, 0]), urdf.model.ctrl_range[:, 1]
    )
    direct = _mujoco_qacc(
        mujoco, str(tmp_path / "chain.urdf"), q, qd, u, gravity=(0, 0, -9.81), applied=applied
    )
    assert _relative_error(ours, direct) < TOLERANCE


def test_urdf_reads_without_mujoco(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco now fails
    model = load_model(_write(tmp_path, "chain.urdf", URDF))
    assert model.num_joints == 3 and model.gravity.tolist() == [0.0, 0.0, -9.81]
    with pytest.raises(ImportError, match=r"twin\.xml needs MuJoCo"):
        load_model(_write(tmp_path, "twin.xml", URDF_TWIN))


# ----------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("kind", ["ball", "free"])
def test_unsupported_mjcf_joint_is_refused_naming_file_and_joint(mujoco, tmp_path, kind):
    text = chain_mjcf(2).replace(
        '<joint name="joint1" type="hinge"', f'<joint name="joint1" type="{kind}"'
    )
    if kind == "free":  # a free joint must sit on a body of the world
        text = text.replace(
            '<body name="link0" pos="0 0 0"><joint name="joint0" type="hinge" axis="0 1 0"',
            '<body name="link0" pos="0 0 0"><joint name="joint0" type="free"',
        )
        text = text.replace('<joint name="joint1" type="free"', '<joint name="joint1" type="hinge"')
    path = _write(tmp_path, "robot.xml", text)
    joint = "joint0" if kind == "free" else "joint1"
    with pytest.raises(ValueError, match=rf"robot\.xml: joint '{joint}' is a {kind} joint"):
        RigidBodyDynamics(path=path, dt=0.05)


@pytest.mark.parametrize("kind", ["floating", "planar"])
def test_unsupported_urdf_joint_is_refused_naming_file_and_joint(tmp_path, kind):
    path = _write(tmp_path, "arm.urdf", URDF.replace('type="prismatic"', f'type="{kind}"'))
    with pytest.raises(ValueError, match=rf"arm\.urdf: joint 'slider' is a {kind} joint"):
        RigidBodyDynamics(path=path, dt=0.05)


def test_bad_files_and_arguments_are_refused(mujoco, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"missing\.urdf"):
        RigidBodyDynamics(path=tmp_path / "missing.urdf", dt=0.05)
    with pytest.raises(ValueError, match=r"unknown robot file type '\.sdf'"):
        RigidBodyDynamics(path=_write(tmp_path, "robot.sdf", "<sdf/>"), dt=0.05)
    with pytest.raises(ValueError, match="friction"):
        RigidBodyDynamics(
            path=_write(
                tmp_path, "f.urdf", URDF.replace('damping="0.3"', 'damping="0.3" friction="0.1"')
            ),
            dt=0.05,
        )
    massless = URDF.replace('<mass value="0.4"/>', '<mass value="0"/>').replace(
        'ixx="0.001" ixy="0.0001" ixz="0" iyy="0.0015" iyz="0" izz="0.0008"',
        'ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"',
    )
    with pytest.raises(ValueError, match=r"singular.*\['wrist'\]"):
        RigidBodyDynamics(path=_write(tmp_path, "m.urdf", massless), dt=0.05)
    with pytest.raises(ValueError, match="tendons"):
        tendon = chain_mjcf(2).replace(
            "<actuator>",
            '<tendon><fixed name="t"><joint joint="joint0" coef="1"/></fixed></tendon><actuator>',
        )
        RigidBodyDynamics(path=_write(tmp_path, "t.xml", tendon), dt=0.05)
    path = _write(tmp_path, "chain.xml", chain_mjcf(2))
    with pytest.raises(ValueError, match="dt must be > 0"):
        RigidBodyDynamics(path=path, dt=0.0)
    with pytest.raises(ValueError, match="gravity must be three finite numbers"):
        RigidBodyDynamics(path=path, dt=0.05, gravity=(0.0, math.nan, -9.81))
    with pytest.raises(ValueError, match="expected trailing sizes"):
        RigidBodyDynamics(path=path, dt=0.05).step(0, torch.zeros(3, 4), torch.zeros(3, 3))


# ----------------------------------------------------------------------------- the Dynamics protocol


def test_protocol_broadcasting_dtype_and_arguments(tmp_path):
    path = _write(tmp_path, "chain.urdf", URDF)
    dynamics = RigidBodyDynamics(path=path, dt=0.05, dtype="float32")
    assert isinstance(dynamics, Dynamics) and (dynamics.state_dim, dynamics.action_dim) == (6, 3)
    x = torch.randn(5, 1, 6, generator=torch.Generator().manual_seed(0))
    out = dynamics.step(0, x, torch.zeros(4, 3))
    assert out.shape == (5, 4, 6) and out.dtype == torch.float32
    exact = RigidBodyDynamics(path=path, dt=0.05).step(0, x.double(), torch.zeros(4, 3))
    assert torch.allclose(out.double(), exact, rtol=1e-4, atol=1e-4)
    assert (
        RigidBodyDynamics(**dynamics.constructor_arguments()).constructor_arguments()
        == dynamics.constructor_arguments()
    )


def test_gradients_flow_through_a_step(tmp_path):
    dynamics = RigidBodyDynamics(path=_write(tmp_path, "chain.urdf", URDF), dt=0.05)
    x = torch.full((2, 6), 0.3, dtype=torch.float64, requires_grad=True)
    u = torch.full((2, 3), 0.5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, u: dynamics.step(0, x, u), (x, u))


@pytest.mark.slow  # compiling takes minutes on a busy 2-core machine
def test_compiled_step_equals_eager(tmp_path, request):
    """Slow: run with ``pytest -m slow``."""
    if "slow" not in (request.config.option.markexpr or ""):
        pytest.skip("slow: run with pytest -m slow")
    path = _write(tmp_path, "chain.urdf", URDF)
    eager = RigidBodyDynamics(path=path, dt=0.05, substeps=2)
    compiled = RigidBodyDynamics(path=path, dt=0.05, substeps=2, compile=True)
    q, qd, u = _states(eager, 16, seed=3)
    x = torch.cat((q, qd), -1)
    for t in range(2):
        expected, x_compiled = eager.step(t, x, u), compiled.step(t, x, u)
        assert compiled._compiled not in (None, False)  # it compiled and did not fall back
        torch.testing.assert_close(x_compiled, expected, rtol=1e-12, atol=1e-12)
        x = expected
