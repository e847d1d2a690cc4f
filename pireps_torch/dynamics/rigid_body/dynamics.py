"""`RigidBodyDynamics`: a robot from an MJCF or URDF file as a batched `Dynamics` (docs/algorithm.md §1).

x = [q, q̇] (size 2n), ũ = one control per actuator (size k). Each control step of dt holds ũ
and takes ``substeps`` steps of h = dt / substeps: semi-implicit Euler (the default),
q̇ ← q̇ + h q̈(q, q̇, ũ), q ← q + h q̇, as `NLinkPendulum` does and as MuJoCo's Euler integrator
does with ``eulerdamp`` disabled; or (``integrator="rk4"``) the classic fourth-order
Runge–Kutta step on (q, q̇) that MuJoCo's RK4 integrator takes (damping explicit), so a
model with ``integrator="RK4"`` and ``substeps`` = dt / its timestep steps as MuJoCo does. q̈ solves M(q) q̈ = τ − c(q, q̇) (forward.py), with the torques
τ = gear · clip(ũ, ctrlrange) (or the affine actuator force, model.py) − damping·q̇ −
stiffness·(q − spring_reference): the saturation is part of the dynamics, as §1 requires.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from pireps_torch.validation import (
    ConfigError,
    check_bool,
    check_choice,
    check_positive_int,
    resolve_dtype,
)

from .forward import TreeTensors, forward_dynamics, joint_torque, mass_matrix_and_bias
from .mjcf import load_mjcf
from .model import RigidBodyModel
from .urdf import load_urdf

log = logging.getLogger(__name__)

MJCF_SUFFIXES = (".xml", ".mjcf")


def load_model(
    path: str | os.PathLike, *, gravity: Sequence[float] | None = None
) -> RigidBodyModel:
    """A `RigidBodyModel` from an MJCF (.xml, .mjcf; read by MuJoCo) or URDF (.urdf) file.

    Args:
        path: the file.
        gravity: world-frame gravity in m/s² to use instead of the file's (MJCF) or of
            (0, 0, −9.81) (URDF, which has none).

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown suffix, or content the torch-native dynamics do not support.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"robot model file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".urdf":
        model = load_urdf(path) if gravity is None else load_urdf(path, gravity=gravity)
    elif suffix in MJCF_SUFFIXES:
        model = load_mjcf(path)
    else:
        raise ValueError(
            f"{path}: unknown robot file type {suffix!r}; expected .urdf or one of {MJCF_SUFFIXES}"
        )
    if gravity is not None:
        values = torch.as_tensor(gravity, dtype=torch.float64)
        if values.shape != (3,) or not torch.isfinite(values).all():
            raise ConfigError(f"gravity must be three finite numbers, got {gravity!r}")
        model = dataclasses.replace(model, gravity=values.clone())
    return model


INTEGRATORS = ("semi_implicit_euler", "rk4")


def _substep(
    c: TreeTensors, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor, h: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One semi-implicit Euler step of h; q, qd (B, n), u (B, k) → (q, qd)."""
    qd = qd + h * forward_dynamics(c, q, qd, joint_torque(c, q, qd, u))
    return q + h * qd, qd


def _rk4_substep(
    c: TreeTensors, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor, h: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One classic Runge–Kutta step of h on (q, q̇) with ũ held, as MuJoCo's mj_RungeKutta
    (tableau c = (0, ½, ½, 1), weights (1, 2, 2, 1)/6); q, qd (B, n), u (B, k) → (q, qd)."""

    def accel(qs: torch.Tensor, qds: torch.Tensor) -> torch.Tensor:
        return forward_dynamics(c, qs, qds, joint_torque(c, qs, qds, u))

    a1 = accel(q, qd)
    v2 = qd + 0.5 * h * a1
    a2 = accel(q + 0.5 * h * qd, v2)
    v3 = qd + 0.5 * h * a2
    a3 = accel(q + 0.5 * h * v2, v3)
    v4 = qd + h * a3
    a4 = accel(q + h * v3, v4)
    q_next = q + (h / 6.0) * (qd + 2.0 * v2 + 2.0 * v3 + v4)
    qd_next = qd + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return q_next, qd_next


class RigidBodyDynamics:
    """A kinematic tree of hinge and slide joints read from an MJCF or URDF file.

    Every method is batched over leading dimensions and computes in the constructor's dtype
    and device (inputs are converted to them); nothing needs MuJoCo after construction.

    Args:
        path: the robot's .xml/.mjcf (MJCF, compiled by MuJoCo) or .urdf file; unsupported
            content (ball or free joints, tendons, …: mjcf.py, urdf.py) is refused here.
        dt: seconds per control step; the control is held constant over it.
        substeps: integration steps of dt / substeps per control step.
        integrator: "semi_implicit_euler" or "rk4" (the module docstring).
        gravity: world-frame gravity in m/s²; None keeps the file's (URDF: (0, 0, −9.81)).
        dtype: floating dtype of every computation.
        device: device of every computation.
        compile: run each substep through ``torch.compile`` (compiled once, for any batch size,
            on the first step: minutes on a busy 2-core machine; if compiling fails a warning
            is logged and the steps run eagerly). Steps that need gradients run eagerly.
    """

    def __init__(
        self,
        *,
        path: str | os.PathLike,
        dt: float,
        substeps: int = 10,
        integrator: str = "semi_implicit_euler",
        gravity: Sequence[float] | None = None,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
        compile: bool = False,
    ) -> None:
        if (
            isinstance(dt, bool)
            or not isinstance(dt, (int, float))
            or not dt > 0
            or not math.isfinite(dt)
        ):
            raise ConfigError(f"dt must be > 0 and finite, got {dt!r}")  # fmt: skip
        check_positive_int("substeps", substeps)
        check_choice("integrator", integrator, INTEGRATORS)
        check_bool("compile", compile)
        self.model = load_model(path, gravity=gravity)
        if self.model.num_actuators == 0:
            raise ValueError(f"{os.fspath(path)}: the model has no actuators to control")
        self.path = os.fspath(path)
        self.dt, self.substeps, self.integrator = float(dt), substeps, integrator
        self._step_fn = _rk4_substep if integrator == "rk4" else _substep
        self.gravity = None if gravity is None else [float(g) for g in gravity]
        self.dtype, self.device = resolve_dtype(dtype), torch.device(device)
        self.compile = compile
        self.num_joints = self.model.num_joints
        self.state_dim = 2 * self.num_joints
        self.action_dim = self.model.num_actuators
        self._tensors = TreeTensors.of(self.model, self.dtype, self.device)
        # The Dynamics protocol's symmetric limit where every control range is ±limit (finite);
        # otherwise None (the ranges still clip ũ inside the step).
        low, high = self.model.ctrl_range[:, 0], self.model.ctrl_range[:, 1]
        symmetric = bool(torch.isfinite(high).all()) and torch.equal(low, -high)
        self.torque_limit = high.to(dtype=self.dtype, device=self.device) if symmetric else None
        self._compiled = None
        self._check_mass_matrix()

    def constructor_arguments(self) -> dict:
        """The constructor's keyword arguments as plain values."""
        return {
            "path": self.path, "dt": self.dt, "substeps": self.substeps,
            "integrator": self.integrator, "gravity": self.gravity, "dtype": str(self.dtype).removeprefix("torch."),
            "device": str(self.device), "compile": self.compile,
        }  # fmt: skip

    def _check_mass_matrix(self) -> None:
        """Refuse a model whose mass matrix is singular at q = reference (a joint moving nothing)."""
        c = TreeTensors.of(self.model, torch.float64, torch.device("cpu"))
        mass, _ = mass_matrix_and_bias(c, c.reference[None], torch.zeros_like(c.reference)[None])
        _, info = torch.linalg.cholesky_ex(mass[0])
        if info.item() != 0:
            diagonal = torch.diagonal(mass[0])
            tiny = [
                self.model.joint_names[i] for i in range(len(diagonal)) if not diagonal[i] > 1e-12
            ]
            raise ValueError(
                f"{self.model.source}: the mass matrix is singular at the reference pose"
                + (f"; joints {tiny} move no mass and have no armature" if tiny else "")
            )

    # ----------------------------------------------------------------------------- dynamics

    def _as(self, value: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(value, dtype=self.dtype, device=self.device)

    def _flat(
        self, *values: torch.Tensor, sizes: Sequence[int]
    ) -> tuple[tuple, list[torch.Tensor]]:
        """Broadcast leading dimensions, flattened to one batch dimension, after a shape check."""
        values = [self._as(v) for v in values]
        if any(v.dim() == 0 or v.shape[-1] != s for v, s in zip(values, sizes, strict=True)):
            raise ValueError(
                f"expected trailing sizes {list(sizes)}, got shapes {[tuple(v.shape) for v in values]}"
            )
        batch = torch.broadcast_shapes(*(v.shape[:-1] for v in values))
        return batch, [
            v.expand(*batch, s).reshape(-1, s) for v, s in zip(values, sizes, strict=True)
        ]

    def forward_dynamics(self, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Joint accelerations q̈ under total controls ũ (saturated by the ctrl ranges).

        Args:
            q, qd: joint coordinates and velocities, shape (..., n).
            u: controls, shape (..., k).

        Returns:
            q̈, shape (..., n) with the broadcast leading dimensions.
        """
        n, k = self.num_joints, self.action_dim
        batch, (q, qd, u) = self._flat(q, qd, u, sizes=(n, n, k))
        c = self._tensors
        return forward_dynamics(c, q, qd, joint_torque(c, q, qd, u)).reshape(*batch, n)

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """M(q) including armature, shape (..., n) → (..., n, n)."""
        n = self.num_joints
        batch, (q,) = self._flat(q, sizes=(n,))
        mass, _ = mass_matrix_and_bias(self._tensors, q, torch.zeros_like(q))
        return mass.reshape(*batch, n, n)

    def step(
        self,
        t: int,
        x: torch.Tensor,
        u: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Advance one control step of dt with ũ held constant (docs/algorithm.md §1).

        Args:
            t: control step index (unused: the system is time-invariant).
            x: states [q, q̇], shape (..., 2n).
            u: total controls ũ, shape (..., k); leading dimensions broadcast against x's.
            generator: unused: the system is deterministic.

        Returns:
            x_{t+1}, shape (..., 2n) with the broadcast leading dimensions.
        """
        n = self.num_joints
        batch, (x, u) = self._flat(x, u, sizes=(self.state_dim, self.action_dim))
        # Contiguous copies: the compiled substep then sees the same strides on every call.
        q, qd = x[:, :n].contiguous(), x[:, n:].contiguous()
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            q, qd = self._substep_fn(x, u)(self._tensors, q, qd, u, h)
        return torch.cat((q, qd), -1).reshape(*batch, self.state_dim)

    def _substep_fn(self, x: torch.Tensor, u: torch.Tensor):
        """The integrator's substep, compiled once (dynamic batch size) when ``compile`` and no
        gradient."""
        substep = self._step_fn
        needs_grad = torch.is_grad_enabled() and (x.requires_grad or u.requires_grad)
        if not self.compile or needs_grad or self._compiled is False:
            return substep
        if self._compiled is None:
            compiled = torch.compile(substep, dynamic=True)

            def guarded(*args):
                try:
                    return compiled(*args)
                except Exception as error:  # noqa: BLE001 - any failure means: run eagerly
                    self._compiled = False
                    log.warning(
                        "torch.compile of the rigid-body substep failed (%s: %s); running eagerly",
                        type(error).__name__, str(error).splitlines()[0] if str(error) else "",
                    )  # fmt: skip
                    return substep(*args)

            self._compiled = guarded
        return self._compiled
