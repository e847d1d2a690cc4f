"""A differentiable stand-in of a `RobotTask`: its model as torch-native rigid-body dynamics.

`RobotTask` steps MuJoCo, which gives no autograd derivatives, so a gradient-based
trajectory optimiser (`pireps_torch.algorithms.ilqr.ILQR`) cannot use it. `TorchNativeRobotTask`
is the same problem in torch ops: the same model file read by
`pireps_torch.dynamics.rigid_body.RigidBodyDynamics` (for a model with MuJoCo's RK4
integrator, the RK4 step at the model's timestep, ``frame_skip`` steps per control step: on
dm_control's acrobot one control step agrees with MuJoCo's to ~1e-14), the same reward (the
task's own `RobotTask.reward_from_errors` with the end effector's and the target's positions
from torch forward kinematics), and the task's horizon, noise, temperature and x_0.
Everything else (rollouts, evaluation) stays with the MuJoCo task; the stand-in is for the
solver only (``policy=linear_gaussian_ilqr`` with ``model:``, docs/robots.md).

Supported: what `RigidBodyDynamics` supports (hinge and slide joints, joint actuators; no
contacts or joint limits, which are ignored with a warning), a state of [qpos, qvel] (no
activations), sites or bodies (centres of mass) as end effector and target, joint targets.
An energy target is refused.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from pireps_torch.describe import describe
from pireps_torch.dynamics.mujoco import resolve_model_path
from pireps_torch.dynamics.rigid_body import RigidBodyDynamics
from pireps_torch.dynamics.rigid_body.forward import kinematics
from pireps_torch.tasks.robot import RobotTask
from pireps_torch.validation import ConfigError

if TYPE_CHECKING:
    from pireps_torch.rollout import Trajectories

_INTEGRATORS = {"RK4": "rk4", "EULER": "semi_implicit_euler"}


class TorchNativeRobotTask:
    """``task`` with torch-native, differentiable dynamics and reward (module docstring).

    Args:
        task: the `RobotTask` to stand in for.
        integrator: "rk4" or "semi_implicit_euler" of `RigidBodyDynamics`; None: the model's
            own (RK4 → "rk4"; Euler → "semi_implicit_euler", which differs from MuJoCo's
            implicit damping by O(h · damping)).

    Raises:
        ConfigError: the task is not a `RobotTask`, has an energy target or activations, or
            its model's integrator has no torch-native counterpart (and none is given).
        ValueError: the model holds what `RigidBodyDynamics` does not support.
    """

    def __init__(self, *, task: RobotTask, integrator: str | None = None) -> None:
        if not isinstance(task, RobotTask):
            raise ConfigError(
                f"task must be a RobotTask (a MuJoCo model), got {type(task).__name__}"
            )
        mj = task.dynamics
        if task.energy_target is not None:
            raise ConfigError(
                "TorchNativeRobotTask does not model the mechanical energy: the task's "
                f"energy_target={task.energy_target!r} is not supported"
            )
        if mj.na or mj.nq != mj.nv or task.state_dim != mj.nq + mj.nv:
            raise ConfigError(
                f"{task.model_file}: the state must be [qpos, qvel] (nq = nv, no activations), "
                f"got nq={mj.nq}, nv={mj.nv}, na={mj.na}"
            )
        if integrator is None:
            name = mj._mujoco.mjtIntegrator(int(mj.model.opt.integrator)).name
            key = name.removeprefix("mjINT_")
            if key not in _INTEGRATORS:
                raise ConfigError(
                    f"{task.model_file} uses MuJoCo's {key} integrator, which has no "
                    f"torch-native counterpart; give integrator= one of {sorted(_INTEGRATORS.values())}"
                )
            integrator = _INTEGRATORS[key]
        self.task, self.integrator = task, integrator
        kw = {"dtype": task.noise_cov.dtype, "device": task.noise_cov.device}
        self.dynamics = RigidBodyDynamics(
            path=resolve_model_path(task.model_file),
            dt=mj.dt,
            substeps=mj.frame_skip,
            integrator=integrator,
            **{k: str(v).removeprefix("torch.") for k, v in kw.items()},
        )
        self.horizon, self.temperature = task.horizon, task.temperature
        self.noise_cov, self.clip_command, self.torque_limit = task.noise_cov, False, None
        # Each point of the task's kinematics: the tree joint whose frame carries it and its
        # constant position in that frame (-1: fixed in the world), read at qpos0.
        names = [] if task._kinematics is None else task._kinematics.points
        self._points = [self._anchor(name) for name in names]

    def _anchor(self, name: str) -> tuple[int, torch.Tensor]:
        """(joint index, offset in its frame) of a site or body (its centre of mass)."""
        mujoco, m = self.task.dynamics._mujoco, self.task.dynamics.model
        data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, data)
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
        if site >= 0:
            body, point = int(m.site_bodyid[site]), data.site_xpos[site]
        else:
            body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            point = data.xipos[body]
        while body > 0 and m.body_jntnum[body] == 0:
            body = int(m.body_parentid[body])
        kw = {"dtype": self.noise_cov.dtype, "device": self.noise_cov.device}
        point = torch.as_tensor(point.copy(), **kw)
        if body == 0:
            return -1, point
        last = int(m.body_jntadr[body] + m.body_jntnum[body] - 1)
        joint = self.dynamics.model.joint_names.index(m.joint(last).name)
        c = self.dynamics._tensors
        rotation, origin, _ = kinematics(c, c.reference[None])
        return joint, rotation[0, joint].mT @ (point - origin[0, joint])

    def constructor_arguments(self) -> dict[str, Any]:
        """The keyword arguments: the task's description and the integrator."""
        return {"task": describe(self.task), "integrator": self.integrator}

    @property
    def state_dim(self) -> int:
        return self.task.state_dim

    @property
    def action_dim(self) -> int:
        return self.task.action_dim

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """The task's saturation (the ctrl ranges)."""
        return self.task.saturate(u)

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The task's x_0 distribution, (N, n)."""
        return self.task.initial_state(num_samples, generator)

    def points(self, states: torch.Tensor) -> torch.Tensor:
        """World positions of the task's end effector and target, (..., n) → (..., k, 3)."""
        n = self.dynamics.num_joints
        q = states[..., :n].reshape(-1, n)
        rotation, origin, _ = kinematics(self.dynamics._tensors, q)
        out = []
        for joint, offset in self._points:
            if joint < 0:
                out.append(offset.expand(q.shape[0], 3))
            else:
                out.append(origin[:, joint] + (rotation[:, joint] @ offset[:, None])[..., 0])
        return torch.stack(out, 1).reshape(*states.shape[:-1], len(out), 3)

    def errors(self, states: torch.Tensor) -> dict[str, torch.Tensor]:
        """`RobotTask.errors` in torch ops: ``joint`` and ``position``, each (...)."""
        task, out = self.task, {}
        if task._joint_index.numel():
            out["joint"] = (states[..., task._joint_index] - task._joint_target).square().sum(-1)
        if task._has_points:
            points = self.points(states)
            goal = points[..., 1, :] if task._target_point is None else task._target_point
            out["position"] = (points[..., 0, :] - goal - task._offset).square().sum(-1)
        return out

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """The task's reward (`RobotTask.reward_from_errors`), differentiable, (T+1, N, n) →
        (T+1, N)."""
        return self.task.reward_from_errors(states, self.errors)

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """The task's evaluation figures."""
        return self.task.metrics(trajectories)

    def __repr__(self) -> str:
        return f"TorchNativeRobotTask({self.task!r}, integrator={self.integrator!r})"
