"""Any MuJoCo model (MJCF or URDF) as a batched `Dynamics`, stepped by MuJoCo's C code.

State x = (qpos, qvel[, act]), size nq + nv + na; action ũ = ``ctrl``, size nu
(docs/algorithm.md §1: ũ is the total control, command plus noise). One control step holds
sat(ũ) = clip(ũ, ctrlrange) for ``frame_skip`` MuJoCo steps (``mj_step``, with the model's
own integrator, contacts and constraints), for all N states in one call of a persistent
``mujoco.rollout.Rollout`` thread pool; the policy is evaluated in torch between the calls,
so the loop is closed at every control step.

A control step is a pure function of (t, x, ũ), as the likelihood ratios of docs/algorithm.md §1
require: every step starts from MuJoCo's state set from x alone, with

- ``qacc_warmstart`` (the constraint solver's starting point) zero, not carried over from
  the previous control step (it is not part of x);
- ``time`` = t · dt;
- mocap poses, ``eq_active``, ``qfrc_applied`` and ``xfrc_applied`` at the model's defaults;
- actuator activations ``act`` part of x (models with ``na > 0``).

Models whose full physics state holds more than that (actuator delay history, plugin
state, plasticity) are refused: x could not represent them.

``mujoco`` (the Python bindings) is an optional dependency: ``pip install 'pireps_torch[mujoco]'``.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pireps_torch.validation import ConfigError, check_positive_int, resolve_dtype

PACKAGE_SCHEME = "pkg://"


def import_mujoco() -> Any:
    """The ``mujoco`` module, or a `ConfigError` saying how to install it."""
    try:
        import mujoco
        import mujoco.rollout  # the submodule is not imported with the package
    except ImportError as err:
        raise ConfigError(
            "the MuJoCo dynamics needs the mujoco Python bindings: "
            f"pip install 'pireps_torch[mujoco]' ({err})"
        ) from err
    return mujoco


def resolve_model_path(model: str | os.PathLike) -> Path:
    """The file a model argument names: a path, or ``pkg://package/path/in/it.xml``.

    ``pkg://`` finds an installed package's folder without importing it (so a package whose
    dependencies are missing still lends its model files).

    Raises:
        ConfigError: naming the argument when the file or the package does not exist.
    """
    if not isinstance(model, (str, os.PathLike)) or not os.fspath(model):
        raise ConfigError(
            f"model must name an MJCF/URDF file (a path, or pkg://<package>/<file>.xml), got {model!r}"
        )
    text = os.fspath(model)
    if not text.startswith(PACKAGE_SCHEME):
        path = Path(text).expanduser()
        if not path.is_file():
            raise ConfigError(f"model: {text} does not exist (or is not a file)")
        return path
    package, _, inner = text[len(PACKAGE_SCHEME) :].partition("/")
    if not package or not inner:
        raise ConfigError(f"model: {text!r} must read pkg://<package>/<path inside it>")
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError(f"model: {text}: no installed package {package!r} (pip install it)")
    for folder in spec.submodule_search_locations:
        path = Path(folder) / inner
        if path.is_file():
            return path
    raise ConfigError(f"model: {text}: package {package!r} has no file {inner!r}")


def load_model(model: str | os.PathLike) -> Any:
    """Compile an MJCF or URDF file (a path or ``pkg://…``) into an ``MjModel``.

    Raises:
        ConfigError: the file is missing, does not parse, or has no actuators.
    """
    mujoco = import_mujoco()
    path = resolve_model_path(model)
    try:
        compiled = mujoco.MjModel.from_xml_path(str(path))
    except (ValueError, mujoco.FatalError) as err:
        raise ConfigError(f"model: {path} does not parse as MJCF/URDF: {err}") from err
    if compiled.nu == 0:
        raise ConfigError(
            f"model: {path} has no actuators (nu = 0); add <actuator> elements "
            "(e.g. <motor joint=... ctrlrange=...>) for the policy to drive"
        )
    return compiled


def _state_layout(mujoco: Any, model: Any, path: str) -> tuple[int, int]:
    """(nstate, na) of the full physics state, checking it is (time, qpos, qvel, act) only."""
    size = mujoco.mj_stateSize
    spec = mujoco.mjtState
    nstate = size(model, spec.mjSTATE_FULLPHYSICS)
    core = spec.mjSTATE_TIME | spec.mjSTATE_QPOS | spec.mjSTATE_QVEL | spec.mjSTATE_ACT
    if nstate != size(model, core):
        extra = nstate - size(model, core)
        raise ConfigError(
            f"model: {path} has {extra} physics state values beyond qpos, qvel and act "
            "(actuator delay history, plugin state or plasticity), which x = (qpos, qvel, act) "
            "cannot hold"
        )
    return nstate, size(model, spec.mjSTATE_ACT)


def default_threads() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class MujocoDynamics:
    """A MuJoCo model stepped for a batch of states, ``frame_skip`` steps per control step.

    Args:
        model: an MJCF/URDF file, or ``pkg://package/path.xml`` inside an installed package.
        frame_skip: MuJoCo steps (of the model's ``timestep``) per control step; dt =
            frame_skip · timestep.
        nthread: threads of the rollout pool; None takes the cores this process may use.
        dtype, device: of the tensors in and out (MuJoCo itself computes in float64 on
            the CPU).

    Attributes:
        model: the compiled ``mujoco.MjModel``.
        state_dim: nq + nv + na. action_dim: nu. dt: seconds per control step.
        ctrl_low, ctrl_high: the clip of ũ per actuator, shape (nu,) (±inf where the
            actuator's ctrl is not limited).
    """

    def __init__(
        self,
        *,
        model: str,
        frame_skip: int = 1,
        nthread: int | None = None,
        dtype: torch.dtype | str = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        check_positive_int("frame_skip", frame_skip)
        if nthread is not None:
            check_positive_int("nthread", nthread)
        mujoco = import_mujoco()
        self._mujoco = mujoco
        self.model = load_model(model)
        self.model_file = os.fspath(model)
        self.nstate, na = _state_layout(mujoco, self.model, self.model_file)
        m = self.model
        self.nq, self.nv, self.na, self.nu = m.nq, m.nv, na, m.nu
        self.state_dim = m.nq + m.nv + na
        self.action_dim = m.nu
        self.frame_skip = frame_skip
        self.timestep = float(m.opt.timestep)
        self.dt = frame_skip * self.timestep
        self.dtype, self.device = resolve_dtype(dtype), torch.device(device)
        limited = m.actuator_ctrllimited.astype(bool)
        low = np.where(limited, m.actuator_ctrlrange[:, 0], -np.inf)
        high = np.where(limited, m.actuator_ctrlrange[:, 1], np.inf)
        kw = {"dtype": self.dtype, "device": self.device}
        self.ctrl_low = torch.as_tensor(low, **kw)
        self.ctrl_high = torch.as_tensor(high, **kw)
        # The Dynamics protocol's symmetric limit, where the ctrlranges are one (±limit on
        # every actuator); otherwise None, and `saturate` is the clip to ctrlrange.
        symmetric = bool(limited.all()) and np.array_equal(low, -high)
        self.torque_limit = self.ctrl_high.clone() if symmetric else None
        self._ctrl_low64 = torch.as_tensor(low, dtype=torch.float64)
        self._ctrl_high64 = torch.as_tensor(high, dtype=torch.float64)
        self.nthread = default_threads() if nthread is None else nthread
        # nthread = 1 runs on the calling thread (no pool); more keep one MjData per thread.
        self._pool = mujoco.rollout.Rollout(nthread=0 if self.nthread == 1 else self.nthread)
        self._data = [mujoco.MjData(m) for _ in range(self.nthread)]
        self._models: list[Any] = []
        self._arguments = {
            "model": self.model_file,
            "frame_skip": frame_skip,
            "nthread": nthread,
            "dtype": str(self.dtype).removeprefix("torch."),
            "device": str(self.device),
        }

    def constructor_arguments(self) -> dict[str, Any]:
        """The keyword arguments that rebuild this dynamics (plain values)."""
        return dict(self._arguments)

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """sat(ũ) = clip(ũ, ctrlrange) per actuator (docs/algorithm.md §1), (..., nu) → (..., nu)."""
        u = torch.as_tensor(u, dtype=self.dtype, device=self.device)
        return torch.maximum(torch.minimum(u, self.ctrl_high), self.ctrl_low)

    def full_states(self, t: int, x: np.ndarray) -> np.ndarray:
        """MuJoCo's full physics states (B, nstate) for our x (B, n) at control step t."""
        state = np.empty((x.shape[0], self.nstate))
        state[:, 0] = t * self.dt
        state[:, 1:] = x
        return state

    def advance(self, t: int, x: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """``frame_skip`` MuJoCo steps from x (B, n) under ctrl (B, nu), float64 numpy.

        Returns:
            MuJoCo's full physics states after each step, (B, frame_skip, nstate).

        Raises:
            FloatingPointError: MuJoCo raised a warning (e.g. unstable accelerations) in
                some rollout and stopped integrating it.
        """
        batch = x.shape[0]
        if len(self._models) != batch:
            self._models = [self.model] * batch
        control = np.ascontiguousarray(
            np.broadcast_to(ctrl[:, None, :], (batch, self.frame_skip, self.nu))
        )
        out = np.empty((batch, self.frame_skip, self.nstate))
        sensors = np.empty((batch, self.frame_skip, self.model.nsensordata))
        self._pool.rollout(
            self._models,
            self._data,
            self.full_states(t, x),
            control,
            skip_checks=True,
            nstep=self.frame_skip,
            state=out,
            sensordata=sensors,
        )
        # rollout stops integrating a trajectory at a MuJoCo warning and repeats its last
        # state, so its clock stops (or restarts at 0 after MuJoCo's reset): look at the time.
        end = t * self.dt + self.frame_skip * self.timestep
        stopped = np.abs(out[:, -1, 0] - end) > 0.5 * self.timestep
        if stopped.any():
            raise FloatingPointError(
                f"MuJoCo stopped {int(stopped.sum())} of {batch} rollouts of {self.model_file} "
                f"at control step {t} with a simulation warning (unstable or NaN accelerations)"
            )
        return out

    def step(
        self,
        t: int,
        x: torch.Tensor,
        u: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Advance one control step of dt with sat(ũ) held constant (docs/algorithm.md §1).

        Args:
            t: control step index (sets MuJoCo's time = t · dt).
            x: states (qpos, qvel[, act]), shape (..., n).
            u: total controls ũ, shape (..., nu); leading dimensions broadcast against x's.
            generator: unused: MuJoCo is deterministic.

        Returns:
            x_{t+1}, shape (..., n) with the broadcast leading dimensions, in the dynamics'
            dtype and device.
        """
        n, m = self.state_dim, self.action_dim
        x = torch.as_tensor(x)
        u = torch.as_tensor(u)
        if x.shape[-1] != n or u.shape[-1] != m:
            raise ValueError(
                f"step expects x (..., {n}) and u (..., {m}) for {self.model_file}, "
                f"got {tuple(x.shape)} and {tuple(u.shape)}"
            )
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        flat_x = x.detach().to("cpu", torch.float64).expand(*batch, n).reshape(-1, n)
        flat_u = u.detach().to("cpu", torch.float64).expand(*batch, m).reshape(-1, m)
        ctrl = torch.maximum(torch.minimum(flat_u, self._ctrl_high64), self._ctrl_low64)
        out = self.advance(t, flat_x.numpy(), ctrl.numpy())
        nxt = torch.from_numpy(np.ascontiguousarray(out[:, -1, 1:]))
        return nxt.reshape(*batch, n).to(self.device, self.dtype)

    def __repr__(self) -> str:
        return (
            f"MujocoDynamics(model={self.model_file!r}, frame_skip={self.frame_skip}, "
            f"nq={self.nq}, nv={self.nv}, na={self.na}, nu={self.nu}, dt={self.dt:g})"
        )


class MujocoKinematics:
    """World positions of sites or bodies of a MuJoCo model, for a batch of states.

    MuJoCo computes them (so every joint type, tendon and equality is as the engine has
    it): a copy of the model compiled with one ``framepos`` sensor per point, evaluated at
    each state by one threaded ``mujoco.rollout`` call of one step whose sensor values are
    those of the state it starts from. Bodies give their centre of mass (``xipos``).

    With ``energy``, also the mechanical energy of each state, kinetic plus potential as
    MuJoCo computes it (its ``potential`` and ``kinetic`` sensors: gravity and springs), from
    the same call (`evaluate`).

    Args:
        dynamics: the `MujocoDynamics` whose states are given.
        points: names of sites or bodies (a site is looked up first); may be empty.
        energy: also evaluate the mechanical energy.

    Raises:
        ConfigError: a name that is neither a site nor a body of the model.
    """

    def __init__(self, dynamics: MujocoDynamics, points: list[str], energy: bool = False) -> None:
        mujoco = dynamics._mujoco
        self.dynamics, self.points = dynamics, list(points)
        path = str(resolve_model_path(dynamics.model_file))
        spec = mujoco.MjSpec.from_file(path)
        model = dynamics.model
        for i, name in enumerate(self.points):
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name) >= 0:
                objtype = mujoco.mjtObj.mjOBJ_SITE
            elif mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) >= 0:
                objtype = mujoco.mjtObj.mjOBJ_BODY
            else:
                sites = [model.site(k).name for k in range(model.nsite)]
                bodies = [model.body(k).name for k in range(1, model.nbody)]
                raise ConfigError(
                    f"{name!r} is neither a site nor a body of {dynamics.model_file} "
                    f"(sites: {sites}; bodies: {bodies})"
                )
            spec.add_sensor(
                name=f"_pireps_point_{i}",
                type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                objtype=objtype,
                objname=name,
            )
        self.energy = bool(energy)
        if self.energy:
            for kind in ("POTENTIAL", "KINETIC"):
                spec.add_sensor(
                    name=f"_pireps_energy_{kind.lower()}",
                    type=getattr(mujoco.mjtSensor, f"mjSENS_E_{kind}"),
                )
        self.model = spec.compile()
        # Positions need no contacts or constraint forces: skip their work in the step.
        disable = mujoco.mjtDisableBit
        self.model.opt.disableflags |= disable.mjDSBL_CONSTRAINT | disable.mjDSBL_CONTACT
        self.model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        # With the model's energy flag on, MuJoCo's kinetic-energy sensor reads data.energy
        # before the step recomputes it (the previous state's value); off, the sensors
        # compute the energy of the state itself.
        self.model.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)
        first = model.nsensordata
        self._columns = slice(first, first + 3 * len(self.points))
        self._energy_columns = slice(self._columns.stop, self._columns.stop + 2)
        self._data = [mujoco.MjData(self.model) for _ in range(dynamics.nthread)]
        self._models: list[Any] = []

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """Positions of the points at each state, (..., n) → (..., k, 3), in the states' dtype."""
        return self.evaluate(states)[0]

    def evaluate(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Positions (..., k, 3) and, with ``energy``, the mechanical energy (...) (else None)
        of states (..., n), in the states' dtype."""
        n = self.dynamics.state_dim
        flat = states.detach().to("cpu", torch.float64).reshape(-1, n).numpy()
        batch = flat.shape[0]
        if len(self._models) != batch:
            self._models = [self.model] * batch
        sensors = np.empty((batch, 1, self.model.nsensordata))
        out = np.empty((batch, 1, self.dynamics.nstate))
        control = np.zeros((batch, 1, self.model.nu))
        self.dynamics._pool.rollout(
            self._models,
            self._data,
            self.dynamics.full_states(0, flat),
            control,
            skip_checks=True,
            nstep=1,
            state=out,
            sensordata=sensors,
        )
        points = torch.from_numpy(np.ascontiguousarray(sensors[:, 0, self._columns]))
        points = points.reshape(*states.shape[:-1], len(self.points), 3)
        points = points.to(states.device, states.dtype)
        if not self.energy:
            return points, None
        energy = torch.from_numpy(sensors[:, 0, self._energy_columns].sum(-1))
        return points, energy.reshape(states.shape[:-1]).to(states.device, states.dtype)
