"""A general path-integral control task on any MuJoCo model (MJCF or URDF file).

The robot, its contacts and its actuators come from the model file; the task adds the
horizon, quadratic costs on joint and end-effector targets over a final reward window, the
control noise σ_w and temperature λ (so R = λ Σ_ε⁻¹, docs/algorithm.md §1), the initial-state
distribution and a success test. ``pireps-train task=mujoco task.model=<file> ...``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch

from pireps_torch.dynamics.mujoco import MujocoDynamics, MujocoKinematics
from pireps_torch.validation import (
    ConfigError,
    check_int_at_least,
    check_non_negative,
    check_positive,
    check_positive_int,
    resolve_dtype,
)

if TYPE_CHECKING:
    from pireps_torch.rollout import Trajectories


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return float(value)


class RobotTask:
    """Reach joint and/or end-effector targets with a MuJoCo robot, scored on a final window.

    Reward on the last ``reward_steps`` states, zero before (docs/algorithm.md §1, r_t(x_t)):
    r = −(w_q Σ_j (q_j − q*_j)² + w_v q̇ᵀq̇ + w_p |p(x) − p*(x)|²), with the joints j of
    ``joint_targets``, p the end effector's position and p* the target's (a fixed point, or a
    site/body of the model, which may move with the state, plus ``target_offset``).

    x_0: the model's qpos0 with ``initial_qpos`` replacing named joints' values, plus
    independent uniform spreads ± ``initial_spread`` on joint positions and
    ± ``initial_velocity_spread`` on all velocities; activations start at 0.

    Evaluation: ``target_error`` is the mean over rollouts of the RMS, over the last
    ``success_steps`` states (the reward window by default),
    of the end-effector distance |p − p*| (m) with an end effector, else of the joint errors
    q_j − q*_j (rad or m); ``success_rate`` the share of rollouts whose RMS is below
    ``success_threshold``; with both targets ``joint_error`` is reported beside.

    Args:
        model: MJCF/URDF file, or ``pkg://package/path.xml`` inside an installed package.
        frame_skip: MuJoCo steps per control step; dt = frame_skip · the model's timestep.
        horizon: T control steps.
        nthread: MuJoCo rollout threads (None: the cores this process may use).
        joint_targets: {joint name: target qpos} of hinge/slide joints.
        joint_weight, velocity_weight, target_weight: w_q, w_v, w_p.
        end_effector: a site or body (its centre of mass) of the model.
        target: the end effector's target, a point [x, y, z] or a site/body name.
        target_offset: added to the target's position, [dx, dy, dz].
        reward_steps: how many final states are rewarded (1 … T+1).
        noise_std: σ_w per actuator (one value for all, or one each); Σ_ε = diag(σ_w²)/dt.
        temperature: λ.
        initial_qpos: {joint name: qpos} replacing qpos0 for hinge/slide joints.
        initial_spread: half-width of the uniform spread of joint positions: one value for
            every hinge/slide joint, or {joint name: half-width}.
        initial_velocity_spread: half-width of the uniform spread of every qvel.
        success_threshold: the RMS error below which a rollout succeeds.
        success_steps: the final states the evaluation scores (None: the reward window);
            e.g. a reward on every state but a success test on the last ones.
        dtype, device: of every tensor of the task (MuJoCo computes in float64 on the CPU).

    Raises:
        ConfigError: the model file is missing, does not parse or has no actuators; a name
            is not in the model; a value is out of range.
    """

    def __init__(
        self,
        *,
        model: str,
        frame_skip: int = 1,
        horizon: int = 100,
        nthread: int | None = None,
        joint_targets: Mapping[str, float] | None = None,
        joint_weight: float = 0.0,
        velocity_weight: float = 0.0,
        end_effector: str | None = None,
        target: Sequence[float] | str | None = None,
        target_offset: Sequence[float] = (0.0, 0.0, 0.0),
        target_weight: float = 0.0,
        reward_steps: int = 1,
        noise_std: float | Sequence[float] = 1.0,
        temperature: float = 1.0,
        initial_qpos: Mapping[str, float] | None = None,
        initial_spread: float | Mapping[str, float] = 0.0,
        initial_velocity_spread: float = 0.0,
        success_threshold: float = 0.05,
        success_steps: int | None = None,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        check_positive_int("horizon", horizon)
        check_int_at_least("reward_steps", reward_steps, 1)
        if reward_steps > horizon + 1:
            raise ConfigError(
                f"reward_steps must be <= horizon + 1 = {horizon + 1}, got {reward_steps}"
            )
        for name, value in (
            ("joint_weight", joint_weight),
            ("velocity_weight", velocity_weight),
            ("target_weight", target_weight),
            ("initial_velocity_spread", initial_velocity_spread),
        ):
            check_non_negative(name, value)
        check_positive("temperature", temperature)
        check_positive("success_threshold", success_threshold)
        if success_steps is not None:
            check_int_at_least("success_steps", success_steps, 1)
            if success_steps > horizon + 1:
                raise ConfigError(
                    f"success_steps must be <= horizon + 1 = {horizon + 1}, got {success_steps}"
                )
        self.success_steps = reward_steps if success_steps is None else success_steps
        kw = {"dtype": resolve_dtype(dtype), "device": torch.device(device)}
        self.dynamics = MujocoDynamics(model=model, frame_skip=frame_skip, nthread=nthread, **kw)
        dyn, self._kw = self.dynamics, kw
        self.model_file = dyn.model_file
        self.horizon, self.temperature, self.reward_steps = (
            horizon,
            float(temperature),
            reward_steps,
        )
        self.joint_weight, self.velocity_weight = float(joint_weight), float(velocity_weight)
        self.target_weight, self.success_threshold = float(target_weight), float(success_threshold)
        self.clip_command, self.torque_limit = False, None  # the dynamics clips ũ to ctrlrange

        # joint targets: qpos addresses and values
        targets = dict(joint_targets or {})
        self._joint_index = torch.tensor(
            [self._scalar_joint("joint_targets", j) for j in targets],
            dtype=torch.long,
            device=kw["device"],
        )
        self._joint_target = torch.tensor(
            [_finite(f"joint_targets.{j}", v) for j, v in targets.items()], **kw
        )
        # end effector and its target
        self.end_effector = end_effector
        self._target_point: torch.Tensor | None = None
        points: list[str] = []
        if (end_effector is None) != (target is None):
            raise ConfigError("end_effector and target go together: give both or neither")
        if end_effector is not None:
            points.append(str(end_effector))
            if isinstance(target, str):
                points.append(target)
            else:
                self._target_point = self._vector("target", target, 3)
        self._offset = self._vector("target_offset", target_offset, 3)
        self._kinematics = MujocoKinematics(dyn, points) if points else None
        if not targets and self._kinematics is None:
            raise ConfigError(
                f"the task on {self.model_file} has no target: give joint_targets and/or "
                "end_effector with target"
            )

        # control noise Σ_ε = diag(σ_w²)/dt (docs/algorithm.md §1)
        std = self._vector("noise_std", noise_std, dyn.action_dim, broadcast=True)
        if not bool((std > 0).all()):
            raise ConfigError(f"noise_std must be > 0, got {std.tolist()}")
        self.noise_std = std
        self.noise_cov = torch.diag(std.square() / dyn.dt)

        # initial state
        m = dyn.model
        qpos0 = torch.as_tensor(m.qpos0.copy(), **kw)
        for j, value in dict(initial_qpos or {}).items():
            qpos0[self._scalar_joint("initial_qpos", j)] = _finite(f"initial_qpos.{j}", value)
        spread = torch.zeros(dyn.state_dim, **kw)
        if isinstance(initial_spread, Mapping):
            for j, value in dict(initial_spread).items():
                check_non_negative(f"initial_spread.{j}", value)
                spread[self._scalar_joint("initial_spread", j)] = float(value)
        else:
            check_non_negative("initial_spread", initial_spread)
            scalar = [a for a in range(m.njnt) if m.jnt_type[a] in self._scalar_types()]
            spread[[int(m.jnt_qposadr[a]) for a in scalar]] = float(initial_spread)
        spread[dyn.nq : dyn.nq + dyn.nv] = float(initial_velocity_spread)
        self._x0 = torch.cat((qpos0, torch.zeros(dyn.nv + dyn.na, **kw)))
        self._spread = spread
        self._arguments = {
            "model": model,
            "frame_skip": frame_skip,
            "horizon": horizon,
            "nthread": nthread,
            "joint_targets": targets or None,
            "joint_weight": joint_weight,
            "velocity_weight": velocity_weight,
            "end_effector": end_effector,
            "target": target if target is None or isinstance(target, str) else list(target),
            "target_offset": list(target_offset),
            "target_weight": target_weight,
            "reward_steps": reward_steps,
            "noise_std": std.tolist(),
            "temperature": temperature,
            "initial_qpos": dict(initial_qpos or {}) or None,
            "initial_spread": dict(initial_spread)
            if isinstance(initial_spread, Mapping)
            else initial_spread,
            "initial_velocity_spread": initial_velocity_spread,
            "success_threshold": success_threshold,
            "success_steps": success_steps,
            "dtype": str(kw["dtype"]).removeprefix("torch."),
            "device": str(kw["device"]),
        }

    # ---- construction helpers ------------------------------------------------------------

    def _scalar_types(self) -> tuple[int, int]:
        joint = self.dynamics._mujoco.mjtJoint
        return (int(joint.mjJNT_HINGE), int(joint.mjJNT_SLIDE))

    def _scalar_joint(self, key: str, name: str) -> int:
        """The qpos address of a hinge or slide joint named ``name``."""
        mujoco, m = self.dynamics._mujoco, self.dynamics.model
        index = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, str(name))
        if index < 0:
            names = [m.joint(a).name for a in range(m.njnt)]
            raise ConfigError(
                f"{key}: {self.model_file} has no joint {name!r}; its joints: {names}"
            )
        if int(m.jnt_type[index]) not in self._scalar_types():
            raise ConfigError(
                f"{key}: joint {name!r} of {self.model_file} is not a hinge or slide joint "
                "(ball and free joints have no scalar position)"
            )
        return int(m.jnt_qposadr[index])

    def _vector(self, key: str, value: Any, size: int, broadcast: bool = False) -> torch.Tensor:
        if broadcast and isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value] * size
        try:
            values = [_finite(key, float(v)) for v in value]
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{key} must be a list of {size} numbers, got {value!r}") from err
        if len(values) != size:
            raise ConfigError(
                f"{key} must have {size} entries for {self.model_file}, got {len(values)}"
            )
        return torch.tensor(values, **self._kw)

    def constructor_arguments(self) -> dict[str, Any]:
        """The keyword arguments that rebuild this task (plain values)."""
        return dict(self._arguments)

    # ---- the Task protocol ---------------------------------------------------------------

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """The command as the robot applies it: clipped to each actuator's ctrlrange."""
        return self.dynamics.saturate(u)

    @property
    def state_dim(self) -> int:
        return self.dynamics.state_dim

    @property
    def action_dim(self) -> int:
        return self.dynamics.action_dim

    def initial_state(
        self, num_samples: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """qpos0 (with ``initial_qpos``) plus uniform spreads, shape (N, n)."""
        u = torch.rand(num_samples, self.state_dim, generator=generator, **self._kw) * 2 - 1
        return self._x0 + u * self._spread

    def errors(self, states: torch.Tensor) -> dict[str, torch.Tensor]:
        """Squared target errors of states (..., n): ``joint`` Σ_j (q_j − q*_j)² and
        ``position`` |p − p*|², each (...)."""
        out = {}
        if self._joint_index.numel():
            out["joint"] = (states[..., self._joint_index] - self._joint_target).square().sum(-1)
        if self._kinematics is not None:
            points = self._kinematics(states)  # (..., 1 or 2, 3)
            goal = points[..., 1, :] if self._target_point is None else self._target_point
            out["position"] = (points[..., 0, :] - goal - self._offset).square().sum(-1)
        return out

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """The quadratic costs on the last ``reward_steps`` states, (T+1, N, n) → (T+1, N)."""
        window = states[-self.reward_steps :]
        errors = self.errors(window)
        nq, nv = self.dynamics.nq, self.dynamics.nv
        cost = self.velocity_weight * window[..., nq : nq + nv].square().sum(-1)
        if "joint" in errors:
            cost = cost + self.joint_weight * errors["joint"]
        if "position" in errors:
            cost = cost + self.target_weight * errors["position"]
        reward = states.new_zeros(states.shape[:-1])
        reward[-self.reward_steps :] = -cost
        return reward

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """``target_error`` (mean RMS over the last ``success_steps`` states), ``success_rate``,
        and ``joint_error`` beside a position target."""
        squared = self.errors(trajectories.states[-self.success_steps :])  # each (W, N)
        rms = {}
        if "joint" in squared:  # over the window and the joints, as the swing-up's balance
            rms["joint"] = (squared["joint"].mean(0) / self._joint_index.numel()).sqrt()
        if "position" in squared:
            rms["position"] = squared["position"].mean(0).sqrt()
        main = rms.get("position", rms.get("joint"))  # (N,)
        figures = {
            "target_error": float(main.mean()),
            "success_rate": float((main < self.success_threshold).to(main.dtype).mean()),
        }
        if len(rms) == 2:
            figures["joint_error"] = float(rms["joint"].mean())
        return figures

    def __repr__(self) -> str:
        return (
            f"RobotTask(model={self.model_file!r}, horizon={self.horizon}, dt={self.dynamics.dt:g})"
        )
