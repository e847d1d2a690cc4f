"""Linear-Gaussian dynamics x_{t+1} = A_t x_t + B_t ũ_t + a_t + w_t, w_t ~ N(0, Σ_t).

The exact check of docs/algorithm.md §6 runs on it, and the model-based variant (§4) rolls out its
fitted per-step models with it. Each of A, B, a, Σ is either constant or given per time step.
"""

from __future__ import annotations

import torch

from pireps_torch.describe import SelfDescribing
from pireps_torch.gaussian import standard_normal
from pireps_torch.validation import resolve_dtype


def _constant_or_per_step(
    name: str,
    value: torch.Tensor,
    shape: tuple[int, ...],
    symbols: str,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    """value checked to be `shape` (constant) or (T, *shape) (one per step), finite.

    symbols spells the shape for the error message, e.g. "n, m".
    """
    value = torch.as_tensor(value, dtype=dtype, device=device)
    if (
        value.dim() not in (len(shape), len(shape) + 1)
        or tuple(value.shape[-len(shape) :]) != shape
    ):
        raise ValueError(
            f"{name} must have shape ({symbols}) or (T, {symbols}) with ({symbols}) = {shape}, "
            f"got {tuple(value.shape)}"
        )
    if not torch.isfinite(value).all():
        raise ValueError(f"{name} must be finite")
    return value


def _psd_factor(noise_cov: torch.Tensor) -> torch.Tensor:
    """S with S Sᵀ = Σ: the Cholesky factor, or V diag(√λ) where Σ is only semi-definite.

    Shapes: noise_cov (..., n, n) -> (..., n, n).
    """
    tolerance = 100 * torch.finfo(noise_cov.dtype).eps * noise_cov.abs().amax().clamp_min(1.0)
    if bool(((noise_cov - noise_cov.mT).abs() > tolerance).any()):
        raise ValueError("noise_cov must be symmetric")
    factor, info = torch.linalg.cholesky_ex(noise_cov)
    if bool((info == 0).all()):
        return factor
    eigenvalues, eigenvectors = torch.linalg.eigh(noise_cov)
    scale = eigenvalues.abs().amax(-1, keepdim=True)
    if bool((eigenvalues < -tolerance * scale.clamp_min(1.0)).any()):
        raise ValueError(
            f"noise_cov must be positive semi-definite, eigenvalues {eigenvalues.tolist()}"
        )
    return eigenvectors * eigenvalues.clamp_min(0.0).sqrt()[..., None, :]


class LinearGaussianDynamics(SelfDescribing):
    """x_{t+1} = A_t x_t + B_t ũ_t + a_t (+ w_t ~ N(0, Σ_t)), constant or time-varying.

    Args:
        A: state matrix, shape (n, n) or (T, n, n).
        B: control matrix, shape (n, m) or (T, n, m).
        offset: a_t, shape (n,) or (T, n); None is zero.
        noise_cov: process noise covariance Σ_t, positive semi-definite, shape (n, n) or
            (T, n, n); None is a deterministic system.
        dt: seconds per step (only recorded: the matrices are already discrete-time).
        dtype: floating dtype of every computation (a torch.dtype or "float64"/"float32").
        device: device of every computation.

    Attributes:
        torque_limit: None: the system does not saturate ũ.
        horizon: T when any argument is time-varying (step then needs 0 <= t < T), else None.
        A, B, offset, noise_cov: as given, expanded to (T, ...) when horizon is not None.
        noise_factor: S with S Sᵀ = noise_cov (Cholesky, or an eigen square root where the
            covariance is singular), or None.
    """

    def __init__(
        self,
        *,
        A: torch.Tensor,
        B: torch.Tensor,
        offset: torch.Tensor | None = None,
        noise_cov: torch.Tensor | None = None,
        dt: float = 1.0,
        dtype: torch.dtype | str = torch.float64,
        device: str | torch.device = "cpu",
    ) -> None:
        dtype = resolve_dtype(dtype) if isinstance(dtype, str) else dtype
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        device = torch.device(device)
        A = torch.as_tensor(A, dtype=dtype, device=device)
        if A.dim() not in (2, 3) or A.shape[-1] != A.shape[-2]:
            raise ValueError(f"A must have shape (n, n) or (T, n, n), got {tuple(A.shape)}")
        n = A.shape[-1]
        B = torch.as_tensor(B, dtype=dtype, device=device)
        if B.dim() not in (2, 3):
            raise ValueError(
                f"B must have shape (n, m) or (T, n, m) with n = {n}, got {tuple(B.shape)}"
            )
        m = B.shape[-1]

        shapes = {
            "A": ((n, n), "n, n"),
            "B": ((n, m), "n, m"),
            "offset": ((n,), "n"),
            "noise_cov": ((n, n), "n, n"),
        }
        given = {"A": A, "B": B, "offset": offset, "noise_cov": noise_cov}
        terms = {
            name: _constant_or_per_step(name, value, *shapes[name], dtype, device)
            for name, value in given.items()
            if value is not None
        }
        lengths = {
            name: value.shape[0]
            for name, value in terms.items()
            if value.dim() > len(shapes[name][0])
        }
        if len(set(lengths.values())) > 1:
            raise ValueError(f"the time-varying arguments must share T, got {lengths}")
        self.horizon: int | None = next(iter(lengths.values()), None)
        if "noise_cov" in terms:
            terms["noise_factor"] = _psd_factor(terms["noise_cov"])
            shapes["noise_factor"] = shapes["noise_cov"]
        if self.horizon is not None:  # one matrix per step, constants as expanded views
            for name, value in terms.items():
                if value.dim() == len(shapes[name][0]):
                    terms[name] = value.expand(self.horizon, *value.shape)
        self.A: torch.Tensor = terms["A"]
        self.B: torch.Tensor = terms["B"]
        self.offset: torch.Tensor | None = terms.get("offset")
        self.noise_cov: torch.Tensor | None = terms.get("noise_cov")
        self.noise_factor: torch.Tensor | None = terms.get("noise_factor")
        self.state_dim = n
        self.action_dim = m
        self.torque_limit: torch.Tensor | None = None
        self.dt = float(dt)
        self.dtype = dtype
        self.device = device

    @classmethod
    def double_integrator(
        cls, *, dt: float, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
    ) -> LinearGaussianDynamics:
        """The 1-D double integrator, x = (position, velocity), ũ = force on a unit mass."""
        A = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=torch.float64)
        B = torch.tensor([[0.5 * dt * dt], [dt]], dtype=torch.float64)
        return cls(A=A, B=B, dt=dt, dtype=dtype, device=device)

    def matrices(
        self, t: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(A_t (n, n), B_t (n, m), a_t (n,) or None, S_t (n, n) or None) at step t."""
        if self.horizon is None:
            return self.A, self.B, self.offset, self.noise_factor
        if not 0 <= t < self.horizon:
            raise IndexError(
                f"t must be in [0, {self.horizon}) for this time-varying system, got {t}"
            )
        return (
            self.A[t],
            self.B[t],
            None if self.offset is None else self.offset[t],
            None if self.noise_factor is None else self.noise_factor[t],
        )

    def step(
        self,
        t: int,
        x: torch.Tensor,
        u: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """x_{t+1} = A_t x + B_t ũ + a_t + S_t ξ, ξ ~ N(0, I) drawn from generator.

        Args:
            t: the step index.
            x: states, shape (..., n).
            u: total controls, shape (..., m); leading dimensions broadcast against x's.
            generator: the randomness of the process noise.

        Returns:
            shape (..., n).
        """
        A, B, offset, factor = self.matrices(t)
        x = torch.as_tensor(x, dtype=self.dtype, device=self.device)
        u = torch.as_tensor(u, dtype=self.dtype, device=self.device)
        if x.shape[-1] != self.state_dim or u.shape[-1] != self.action_dim:
            raise ValueError(
                f"step expects x (..., {self.state_dim}) and u (..., {self.action_dim}), "
                f"got {tuple(x.shape)} and {tuple(u.shape)}"
            )
        x_next = x @ A.T + u @ B.T  # (..., n)
        if offset is not None:
            x_next = x_next + offset
        if factor is not None:
            noise = standard_normal(
                x_next.shape, generator=generator, dtype=self.dtype, device=self.device
            )
            x_next = x_next + noise @ factor.T
        return x_next
