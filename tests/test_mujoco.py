"""The MuJoCo dynamics and the robot task: the batched closed loop equals a plain Python
``mj_step`` loop bit for bit, the double link as MJCF agrees with the analytic model, and bad
models are refused before anything runs."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")

from pireps_torch.dynamics.mujoco import MujocoDynamics, MujocoKinematics  # noqa: E402
from pireps_torch.policies import LinearGaussianPolicy  # noqa: E402
from pireps_torch.rollout import rollout  # noqa: E402
from pireps_torch.tasks import SwingUpTask  # noqa: E402
from pireps_torch.tasks.robot import RobotTask  # noqa: E402
from pireps_torch.validation import ConfigError  # noqa: E402

DOUBLE_LINK = "pkg://pireps_torch/models/double_link.xml"

# An arm that hits a free box lying on the floor: contacts (so the solver's warm start could
# matter), a quaternion (nq = 8 != nv = 7), a filter actuator (na = 1), two ctrl ranges.
CONTACT_XML = """
<mujoco>
  <option timestep="0.005"/>
  <worldbody>
    <geom type="plane" size="2 2 .1"/>
    <body name="arm" pos="0 0 0.12">
      <joint name="hinge" type="hinge" axis="0 0 1" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" mass="0.5"/>
      <site name="tip" pos="0.4 0 0"/>
    </body>
    <body name="box" pos="0.3 0.12 0.05">
      <freejoint name="box"/>
      <geom type="box" size="0.05 0.05 0.05" mass="0.2"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="hinge" ctrllimited="true" ctrlrange="-1 1"/>
    <general joint="hinge" dyntype="filter" dynprm="0.05" gainprm="2" ctrllimited="true"
             ctrlrange="-0.5 0.5"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def contact_model(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("models") / "contact.xml"
    path.write_text(CONTACT_XML)
    return path


def _contact_task(path: Path, nthread: int) -> RobotTask:
    return RobotTask(
        model=str(path),
        frame_skip=4,
        horizon=25,
        nthread=nthread,
        joint_targets={"hinge": 1.0},
        joint_weight=1.0,
        reward_steps=5,
        noise_std=2.0,
        initial_spread={"hinge": 0.3},
        initial_velocity_spread=0.5,
    )


def _random_policy(task, seed: int = 1) -> LinearGaussianPolicy:
    policy = LinearGaussianPolicy(
        horizon=task.horizon, state_dim=task.state_dim, action_dim=task.action_dim
    )
    gen = torch.Generator().manual_seed(seed)
    policy.offset.normal_(generator=gen)
    policy.gain.normal_(generator=gen).mul_(0.5)
    return policy


def _mj_step_loop(model, policy, x0: torch.Tensor, noise: torch.Tensor, frame_skip: int):
    """The reference: one MjData per trajectory and a plain Python loop of mj_step, the
    feedback computed from the loop's own states at every control step (for all states at
    once: a matmul of one row can round differently from the same row in a batch), the warm
    start zeroed and the time set at each control step, as MujocoDynamics documents."""
    nq, nv = model.nq, model.nv
    low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    dt = frame_skip * model.opt.timestep
    horizon, num = noise.shape[0], x0.shape[0]
    data = [mujoco.MjData(model) for _ in range(num)]
    states = [x0.clone()]
    for t in range(horizon):
        commands = policy.mean(t, states[-1]) + noise[t]  # (N, m)
        after = []
        for i in range(num):
            x, d = states[-1][i].numpy(), data[i]
            d.qpos[:], d.qvel[:], d.act[:] = x[:nq], x[nq : nq + nv], x[nq + nv :]
            d.qacc_warmstart[:] = 0.0
            d.time = t * dt
            d.ctrl[:] = np.clip(commands[i].numpy(), low, high)
            for _ in range(frame_skip):
                mujoco.mj_step(model, d)
            after.append(torch.from_numpy(np.concatenate((d.qpos, d.qvel, d.act))))
        states.append(torch.stack(after))
    return torch.stack(states)


@pytest.mark.parametrize("nthread", [1, 2])
def test_batched_closed_loop_equals_a_python_mj_step_loop_bit_for_bit(contact_model, nthread):
    task = _contact_task(contact_model, nthread)
    assert (task.state_dim, task.action_dim) == (8 + 7 + 1, 2)
    policy = _random_policy(task)
    traj = rollout(task, policy, 6, generator=torch.Generator().manual_seed(3), deterministic=True)
    # the controls hit both ctrl ranges, so the clip is exercised
    assert (traj.controls.abs() > torch.tensor([1.0, 0.5])).any(dim=(0, 1)).all()
    reference = _mj_step_loop(task.dynamics.model, policy, traj.states[0], traj.noise, 4)
    box_moved = (reference[-1, :, 1:4] - reference[0, :, 1:4]).norm(dim=-1) > 1e-3
    assert box_moved.any(), "the arm should hit the box in some rollouts (contacts)"
    assert torch.equal(traj.states, reference)


def test_step_is_a_pure_function_of_time_state_and_control(contact_model):
    """No solver warm start or other MuJoCo data carries over from one call to the next."""
    dyn = MujocoDynamics(model=str(contact_model), frame_skip=4, nthread=1)
    task = _contact_task(contact_model, 1)
    gen = torch.Generator().manual_seed(0)
    x = task.initial_state(5, gen)
    u = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    first = dyn.step(3, x, u)
    dyn.step(0, task.initial_state(7, gen), torch.zeros(7, 2, dtype=torch.float64))
    assert torch.equal(dyn.step(3, x, u), first)
    # leading dimensions broadcast: one state under several controls
    both = dyn.step(3, x[0], u[:2])
    assert torch.equal(both[0], first[0])


def test_kinematics_are_mujocos_site_and_body_positions(contact_model):
    task = _contact_task(contact_model, 1)
    kin = MujocoKinematics(task.dynamics, ["tip", "box"])
    states = task.initial_state(4, torch.Generator().manual_seed(2))
    points = kin(states)
    model = task.dynamics.model
    data = mujoco.MjData(model)
    for i in range(4):
        data.qpos[:] = states[i, : model.nq].numpy()
        mujoco.mj_kinematics(model, data)
        assert np.array_equal(points[i, 0].numpy(), data.site("tip").xpos)
        assert np.array_equal(points[i, 1].numpy(), data.body("box").xipos)


def test_end_effector_target_reward(contact_model):
    task = RobotTask(
        model=str(contact_model),
        horizon=3,
        end_effector="tip",
        target=[0.0, 0.4, 0.12],
        target_weight=2.0,
        reward_steps=2,
    )
    x = task.initial_state(1).expand(4, 1, -1)  # qpos0: the tip at (0.4, 0, 0.12)
    reward = task.reward(x)
    expected = -2.0 * (0.4**2 + 0.4**2)
    assert reward[:2].abs().max() == 0
    assert torch.allclose(reward[2:], torch.full((2, 1), expected, dtype=torch.float64))


# ---- the double link as MJCF against the analytic model ---------------------------------


def _double_link(integrator: str, eulerdamp: bool = False) -> MujocoDynamics:
    dyn = MujocoDynamics(model=DOUBLE_LINK, frame_skip=10, nthread=1)
    opt = dyn.model.opt
    opt.integrator = getattr(mujoco.mjtIntegrator, integrator)
    if eulerdamp:
        opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    return dyn


def _one_step_gap(dyn: MujocoDynamics, integrator: str) -> float:
    analytic = SwingUpTask(num_links=2, integrator=integrator).dynamics
    gen = torch.Generator().manual_seed(0)
    x = (torch.rand(200, 4, generator=gen, dtype=torch.float64) * 2 - 1) * torch.tensor(
        [3.2, 3.2, 8.0, 8.0], dtype=torch.float64
    )
    u = (torch.rand(200, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 12  # past the limit
    return float((dyn.step(0, x, u) - analytic.step(0, x, u)).abs().max())


def test_double_link_mjcf_is_the_analytic_map_to_rounding():
    """MuJoCo's Euler with eulerdamp disabled is SwingUpTask's semi-implicit Euler and MuJoCo's
    RK4 its rk4 (to rounding); Euler with implicit damping (MuJoCo's default) and
    implicitfast are other maps, O(h) apart."""
    assert _one_step_gap(_double_link("mjINT_EULER"), "semi_implicit_euler") < 1e-11
    assert _one_step_gap(_double_link("mjINT_RK4"), "rk4") < 1e-11
    assert _one_step_gap(_double_link("mjINT_EULER", eulerdamp=True), "semi_implicit_euler") > 1e-6
    assert _one_step_gap(_double_link("mjINT_IMPLICITFAST"), "semi_implicit_euler") > 1e-4


def test_double_link_task_trajectories_match_the_swing_up_task():
    """The config pair task=double_link / task=double_link_mujoco: the same x_0, noise and
    policy give the same trajectories, to integrator rounding amplified over 70 steps."""
    analytic = SwingUpTask(num_links=2)
    robot = RobotTask(
        model=DOUBLE_LINK,
        frame_skip=10,
        horizon=70,
        nthread=1,
        joint_targets={"joint0": 0.0, "joint1": 0.0},
        joint_weight=1e4,
        reward_steps=20,
        noise_std=0.5**0.5,
        initial_qpos={"joint0": np.pi},
        initial_spread=0.05,
        initial_velocity_spread=0.1,
        success_threshold=0.15,
    )
    assert torch.equal(robot.noise_cov, analytic.noise_cov)
    policy = _random_policy(analytic, seed=4)
    policy.gain.mul_(0.1)
    a = rollout(analytic, policy, 50, generator=torch.Generator().manual_seed(5))
    b = rollout(robot, policy, 50, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.states[0], b.states[0])
    gap = (a.states - b.states).abs().amax(dim=(1, 2))
    assert gap[1] < 1e-12 and gap.max() < 1e-8
    assert torch.allclose(a.rewards, b.rewards, rtol=1e-8, atol=1e-6)
    ma, mb = analytic.metrics(a), robot.metrics(b)
    assert mb["target_error"] == pytest.approx(ma["balance_error"], rel=1e-8)


# ---- bad input ---------------------------------------------------------------------------


def test_a_missing_file_is_refused_naming_it(tmp_path):
    missing = tmp_path / "nope.xml"
    with pytest.raises(ConfigError, match=re.escape(f"model: {missing} does not exist")):
        RobotTask(model=str(missing), joint_targets={"a": 0.0})
    with pytest.raises(ConfigError, match="no installed package 'no_such_pkg'"):
        MujocoDynamics(model="pkg://no_such_pkg/robot.xml")


def test_an_unparsable_file_is_refused_naming_it(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ConfigError, match=re.escape(f"model: {bad} does not parse as MJCF/URDF")):
        MujocoDynamics(model=str(bad))


def test_a_model_without_actuators_is_refused(tmp_path):
    path = tmp_path / "passive.xml"
    path.write_text(
        '<mujoco><worldbody><body><joint type="hinge"/><geom size=".1"/></body>'
        "</worldbody></mujoco>"
    )
    with pytest.raises(ConfigError, match=re.escape(f"model: {path} has no actuators")):
        MujocoDynamics(model=str(path))


def test_unknown_names_are_refused_with_the_models_names(contact_model):
    with pytest.raises(
        ConfigError, match=r"joint_targets: .* has no joint 'elbow'; its joints: \['hinge', 'box'\]"
    ):
        RobotTask(model=str(contact_model), joint_targets={"elbow": 0.0})
    with pytest.raises(ConfigError, match="not a hinge or slide joint"):
        RobotTask(model=str(contact_model), joint_targets={"box": 0.0})
    with pytest.raises(ConfigError, match="'hand' is neither a site nor a body"):
        RobotTask(model=str(contact_model), end_effector="hand", target=[0, 0, 0])
    with pytest.raises(ConfigError, match="noise_std must have 2 entries"):
        RobotTask(model=str(contact_model), joint_targets={"hinge": 0.0}, noise_std=[1, 2, 3])


def test_the_command_line_refuses_a_missing_model_with_exit_code_2(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "pireps_torch.cli",
        "task=mujoco",
        "task.model=/nonexistent.xml",
        f"hydra.run.dir={tmp_path / 'run'}",
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 2, run.stderr
    assert "task.model: /nonexistent.xml does not exist" in run.stderr
    assert not (tmp_path / "run").exists()


def test_every_robot_config_builds_or_names_what_it_lacks():
    from helpers import compose_config

    from pireps_torch.cli import build

    with pytest.raises(ConfigError, match=r"task\.model must name an MJCF/URDF file .* got None"):
        build(compose_config("task=mujoco"))
    for config, package, dims in (
        ("double_link_mujoco", "pireps_torch", (4, 2)),
        ("acrobot", "dm_control", (4, 1)),
        ("pusher_reach", "gymnasium", (22, 7)),
    ):
        if importlib.util.find_spec(package) is None:
            continue
        parts = build(compose_config(f"task={config}", "task.nthread=1"))
        assert (parts["task"].state_dim, parts["task"].action_dim) == dims
        assert parts["policy"].horizon == parts["task"].horizon


def test_a_policy_that_does_not_fit_the_model_is_refused_before_the_run(contact_model):
    from helpers import compose_config

    from pireps_torch.cli import build

    cfg = compose_config(
        "task=mujoco",
        f"task.model={contact_model}",
        "task.joint_targets={hinge: 0.0}",
        "+policy.action_dim=3",
    )
    with pytest.raises(
        ConfigError, match=r"policy\.action_dim=3 does not fit the task, whose action_dim is 2"
    ):
        build(cfg)
    assert (
        build(
            compose_config(
                "task=mujoco", f"task.model={contact_model}", "task.joint_targets={hinge: 0.0}"
            )
        )["policy"].action_dim
        == 2
    )
