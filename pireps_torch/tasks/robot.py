"""A general path-integral control task on any MuJoCo model (MJCF or URDF file).

The robot, its contacts and its actuators come from the model file; the task adds the
horizon, quadratic costs on joint and end-effector targets over a final reward window, the
control noise σ_w and temperature λ (so R = λ Σ_ε⁻¹, docs/algorithm.md §1), the initial-state
distribution and a success test. ``pireps-train task=mujoco task.model=<file> ...``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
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
    r = −s_t (w_q Σ_j (q_j − q*_j)² + v_t w_v q̇ᵀq̇ + w_p |p(x) − p*(x)|² + w_E (E(x) − E*)²),
    with the joints j of ``joint_targets``, p the end effector's position and p* the target's
    (a fixed point, or a site/body of the model, which may move with the state, plus
    ``target_offset``), E the mechanical energy (kinetic + potential, MuJoCo's) and E* its
    target (``energy_target``: a number, or the energy of a pose at rest);
    v_t = 1 on the last ``velocity_steps`` states (the whole window by default) and 0 before,
    s_t = ``final_scale`` on the last ``final_steps`` states and 1 before.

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
        energy_target: E* in J, or {joint name: qpos}: the energy of qpos0 with these
            joints replaced, at rest (e.g. upright); None: no energy cost.
        energy_weight: w_E.
        reward_steps: how many final states are rewarded (1 … T+1).
        velocity_steps: the velocity cost applies to the last this many states only
            (1 … ``reward_steps``; None: the whole reward window), e.g. arrive at rest.
        final_steps, final_scale: the costs of the last ``final_steps`` states
            (0 … ``reward_steps``) are multiplied by ``final_scale`` (> 0), e.g. a dense cost
            that guides the movement and a heavier one on the states that must hold the goal.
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
        energy_target: float | Mapping[str, float] | None = None,
        energy_weight: float = 0.0,
        reward_steps: int = 1,
        velocity_steps: int | None = None,
        final_steps: int = 0,
        final_scale: float = 1.0,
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
        if velocity_steps is not None:
            check_int_at_least("velocity_steps", velocity_steps, 1)
            if velocity_steps > reward_steps:
                raise ConfigError(
                    f"velocity_steps must be <= reward_steps = {reward_steps}, got {velocity_steps}"
                )
        check_int_at_least("final_steps", final_steps, 0)
        if final_steps > reward_steps:
            raise ConfigError(
                f"final_steps must be <= reward_steps = {reward_steps}, got {final_steps}"
            )
        check_positive("final_scale", final_scale)
        for name, value in (
            ("joint_weight", joint_weight),
            ("velocity_weight", velocity_weight),
            ("target_weight", target_weight),
            ("energy_weight", energy_weight),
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
        self.velocity_steps = reward_steps if velocity_steps is None else velocity_steps
        self.final_steps, self.final_scale = final_steps, float(final_scale)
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
        energy = energy_target is not None
        self._kinematics = (
            MujocoKinematics(dyn, points, energy=energy) if points or energy else None
        )
        self._has_points = bool(points)
        if not targets and self._kinematics is None:
            raise ConfigError(
                f"the task on {self.model_file} has no target: give joint_targets, "
                "end_effector with target, and/or energy_target"
            )
        self.energy_weight = float(energy_weight)
        self.energy_target: float | None = None
        if isinstance(energy_target, Mapping):
            pose = torch.as_tensor(dyn.model.qpos0.copy(), **kw)
            for j, value in dict(energy_target).items():
                pose[self._scalar_joint("energy_target", j)] = _finite(f"energy_target.{j}", value)
            rest = torch.cat((pose, torch.zeros(dyn.nv + dyn.na, **kw)))
            self.energy_target = float(self._kinematics.evaluate(rest)[1])
        elif energy:
            self.energy_target = _finite("energy_target", energy_target)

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
            "energy_target": dict(energy_target)
            if isinstance(energy_target, Mapping)
            else energy_target,
            "energy_weight": energy_weight,
            "reward_steps": reward_steps,
            "velocity_steps": velocity_steps,
            "final_steps": final_steps,
            "final_scale": final_scale,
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
        """Squared target errors of states (..., n): ``joint`` Σ_j (q_j − q*_j)²,
        ``position`` |p − p*|² and ``energy`` (E − E*)², each (...)."""
        out = {}
        if self._joint_index.numel():
            out["joint"] = (states[..., self._joint_index] - self._joint_target).square().sum(-1)
        if self._kinematics is not None:
            points, energy = self._kinematics.evaluate(states)  # (..., 0, 1 or 2, 3), (...)
            if self._has_points:
                goal = points[..., 1, :] if self._target_point is None else self._target_point
                out["position"] = (points[..., 0, :] - goal - self._offset).square().sum(-1)
            if energy is not None:
                out["energy"] = (energy - self.energy_target).square()
        return out

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """The quadratic costs on the last ``reward_steps`` states (velocity cost on the last
        ``velocity_steps``, × ``final_scale`` on the last ``final_steps``), (T+1, N, n) →
        (T+1, N)."""
        return self.reward_from_errors(states, self.errors)

    def reward_from_errors(
        self, states: torch.Tensor, errors: Callable[[torch.Tensor], dict[str, torch.Tensor]]
    ) -> torch.Tensor:
        """`reward` with the squared target errors of the window computed by ``errors`` (a
        function like `errors`), e.g. a differentiable stand-in's (tasks/torch_native.py),
        (T+1, N, n) → (T+1, N)."""
        window = states[-self.reward_steps :]
        errors = errors(window)
        nq, nv = self.dynamics.nq, self.dynamics.nv
        cost = window.new_zeros(window.shape[:-1])
        if self.velocity_weight:
            speed = window[-self.velocity_steps :, ..., nq : nq + nv].square().sum(-1)
            cost[-self.velocity_steps :] = self.velocity_weight * speed
        if "joint" in errors:
            cost = cost + self.joint_weight * errors["joint"]
        if "position" in errors:
            cost = cost + self.target_weight * errors["position"]
        if "energy" in errors:
            cost = cost + self.energy_weight * errors["energy"]
        if self.final_steps and self.final_scale != 1.0:
            cost[-self.final_steps :] = cost[-self.final_steps :] * self.final_scale
        reward = states.new_zeros(states.shape[:-1])
        reward[-self.reward_steps :] = -cost
        return reward

    def metrics(self, trajectories: Trajectories) -> dict[str, float]:
        """``target_error`` (mean RMS over the last ``success_steps`` states: of the position,
        else the joints, else the energy), ``success_rate``, and beside it ``joint_error`` /
        ``energy_error`` (J) of the other targets."""
        squared = self.errors(trajectories.states[-self.success_steps :])  # each (W, N)
        rms = {}
        if "joint" in squared:  # over the window and the joints, as the swing-up's balance
            rms["joint"] = (squared["joint"].mean(0) / self._joint_index.numel()).sqrt()
        if "position" in squared:
            rms["position"] = squared["position"].mean(0).sqrt()
        if "energy" in squared:
            rms["energy"] = squared["energy"].mean(0).sqrt()
        main = rms.get("position", rms.get("joint", rms.get("energy")))  # (N,)
        figures = {
            "target_error": float(main.mean()),
            "success_rate": float((main < self.success_threshold).to(main.dtype).mean()),
        }
        if "position" in rms and "joint" in rms:
            figures["joint_error"] = float(rms["joint"].mean())
        if "energy" in rms and main is not rms["energy"]:
            figures["energy_error"] = float(rms["energy"].mean())
        return figures

    def __repr__(self) -> str:
        return (
            f"RobotTask(model={self.model_file!r}, horizon={self.horizon}, dt={self.dynamics.dt:g})"
        )
