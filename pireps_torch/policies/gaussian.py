"""`GaussianPolicy`: what the Gaussian policy families share.

Each family commands u ~ N(μ_t(x), Σ_t) (a mixture: per expert) and fits Σ_t the same way,
the weighted residual covariance of the total control minus the control noise, projected
onto {Σ ⪰ min_std² I} (docs/algorithm.md §2 step 5). The base holds that, the exploration
covariance buffer, `act`, `sample`, `exploration_std`, the constructor checks and
`for_task`; a family adds its mean (`mean`, and `means` for all steps at once), its
density (`log_prob`) and its fit (`fit`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from pireps_torch.describe import SelfDescribing, plain
from pireps_torch.distributed import LOCAL, SampleGroup
from pireps_torch.gaussian import project_psd
from pireps_torch.validation import (
    check_device,
    check_finite,
    check_positive,
    check_positive_int,
    check_step,
    check_tensor,
    resolve_dtype,
)

if TYPE_CHECKING:
    from pireps_torch.tasks.base import Task


class GaussianPolicy(SelfDescribing, nn.Module):
    """Base of the Gaussian families: exploration Σ_t, its fit, sampling and acting.

    Args (of every family):
        horizon: T. state_dim: n. action_dim: m.
        init_std: initial exploration std (Σ = init_std² I).
        min_std: eigenvalue floor of the exploration std after each fit.
        dtype, device: of the parameters.
        cov_shape: the leading shape of the covariance buffer, (T,) by default, (T, K) for
            a mixture of K experts (not a constructor argument of the families).

    Buffers:
        cov: Σ, shape (*cov_shape, m, m), exploration only (the control noise excluded).
    """

    horizon: int
    state_dim: int
    action_dim: int
    min_std: float
    cov: torch.Tensor

    def __init__(
        self,
        *,
        horizon: int,
        state_dim: int,
        action_dim: int,
        init_std: float,
        min_std: float,
        dtype: torch.dtype | str,
        device: str | torch.device,
        cov_shape: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        for name, value in (
            ("horizon", horizon),
            ("state_dim", state_dim),
            ("action_dim", action_dim),
        ):
            check_positive_int(name, value)
        check_positive("init_std", init_std)
        check_positive("min_std", min_std)
        self.horizon, self.state_dim, self.action_dim = horizon, state_dim, action_dim
        self.min_std = float(min_std)
        self._kw = {"dtype": resolve_dtype(dtype), "device": check_device("device", device)}
        shape = (horizon,) if cov_shape is None else tuple(cov_shape)
        eye = torch.eye(action_dim, **self._kw)
        self.register_buffer("cov", (init_std**2 * eye).expand(*shape, -1, -1).clone())

    @classmethod
    def for_task(cls, task: Task, **kwargs: Any) -> GaussianPolicy:
        """A policy covering ``task``: its horizon and dimensions, on its dtype and device.

        Args:
            task: gives ``horizon``, ``state_dim``, ``action_dim``, and dtype and device
                (those of ``task.noise_cov``).
            kwargs: the family's other arguments (and ``dtype``/``device`` to override).

        Example:
            >>> policy = LinearGaussianPolicy.for_task(SwingUpTask(), init_std=2.0)
        """
        for name in ("horizon", "state_dim", "action_dim", "noise_cov"):
            if not hasattr(task, name):
                raise TypeError(
                    f"for_task(task) needs a task (horizon, state_dim, action_dim, noise_cov); "
                    f"{type(task).__name__} has no {name}"
                )
        for name in ("horizon", "state_dim", "action_dim"):
            if name in kwargs and kwargs[name] != getattr(task, name):
                raise ValueError(
                    f"{name}={kwargs[name]!r} does not fit the task, whose {name} is "
                    f"{getattr(task, name)}; for_task takes it from the task (leave {name} out)"
                )
        arguments = {
            "horizon": task.horizon,
            "state_dim": task.state_dim,
            "action_dim": task.action_dim,
            "dtype": task.noise_cov.dtype,
            "device": task.noise_cov.device,
            **kwargs,
        }
        return cls(**arguments)

    def constructor_arguments(self) -> dict[str, Any]:
        """The constructor's arguments (`SelfDescribing`), with ``dtype`` and ``device``
        those of the tensors now (after a ``.to(…)``, the policy is rebuilt where it is)."""
        arguments = super().constructor_arguments()
        arguments.update(dtype=plain(self.cov.dtype), device=plain(self.cov.device))
        return arguments

    def mean(self, t: int, x: torch.Tensor) -> torch.Tensor:
        """The deterministic command μ_t(x), (..., m) for x (..., n)."""
        raise NotImplementedError

    # ------------------------------------------------------------ argument checks
    # `mean` runs at every step of a rollout: its check is a few attribute compares; the
    # messages are built only when one fails.
    def _check_step_input(self, t: object, x: object) -> int:
        """``t`` an integer step in 0 … T−1 and ``x`` (..., n) on the policy's dtype and
        device; returns t as an int. TypeError/IndexError/ValueError naming the argument."""
        if type(t) is not int or not 0 <= t < self.horizon:
            t = check_step(t, self.horizon)
        cov = self.cov
        if (
            type(x) is not torch.Tensor
            or x.dtype != cov.dtype
            or x.device != cov.device
            or x.ndim == 0
            or x.shape[-1] != self.state_dim
        ):
            check_tensor("x", x, last=self.state_dim, dtype=cov.dtype, device=cov.device)
        return t

    def _check_all_steps(self, x: object, u_total: object = None, noise_cov: object = None) -> None:
        """x (T, ..., n), ũ (T, ..., m) of the same leading shape, Σ_ε (m, m), all on the
        policy's dtype and device (`log_prob`, `means`)."""
        kw = {"dtype": self.cov.dtype, "device": self.cov.device}
        check_tensor("x", x, last=self.state_dim, min_ndim=2, **kw)
        if x.shape[0] != self.horizon:
            raise ValueError(
                f"x must have shape (T={self.horizon}, …, n={self.state_dim}) (one entry per step "
                f"of the policy's horizon), got {tuple(x.shape)}"
            )
        if u_total is not None:
            check_tensor("u_total", u_total, last=self.action_dim, **kw)
            if u_total.shape[:-1] != x.shape[:-1]:
                raise ValueError(
                    f"u_total must have shape {(*x.shape[:-1], self.action_dim)} (that of x with "
                    f"m={self.action_dim} last), got {tuple(u_total.shape)}"
                )
        if noise_cov is not None:
            check_tensor("noise_cov", noise_cov, last=None, **kw)
            if noise_cov.shape != (self.action_dim, self.action_dim):
                raise ValueError(
                    f"noise_cov must have shape (m, m) = {(self.action_dim, self.action_dim)}, "
                    f"got {tuple(noise_cov.shape)}"
                )

    def _check_fit_input(
        self,
        x: object,
        u_total: object,
        weights: object,
        noise_cov: object,
        group: SampleGroup = LOCAL,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The data of `fit`: x (T, N, n), ũ (T, N, m), weights (T, N) ≥ 0 whose rows sum to
        1 (over the processes of ``group``), Σ_ε (m, m), finite, floating, on the policy's
        device. Returns x, ũ, weights in the policy's dtype (data of another floating dtype
        is converted)."""
        dtype, device = self.cov.dtype, self.cov.device
        shapes = f"(T={self.horizon}, N, n={self.state_dim}), (T, N, m={self.action_dim}), (T, N)"
        parts = (("x", x), ("u_total", u_total), ("weights", weights), ("noise_cov", noise_cov))
        for name, value in parts:
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
            if not value.is_floating_point():
                raise TypeError(f"{name} must be a floating-point tensor, got {value.dtype}")
            if value.device != device:
                raise ValueError(
                    f"{name} is on {value.device} but the policy is on {device}; move it with "
                    f"{name}.to({str(device)!r})"
                )
        if (
            x.ndim != 3
            or x.shape[0] != self.horizon
            or x.shape[-1] != self.state_dim
            or u_total.shape != (*x.shape[:2], self.action_dim)
            or weights.shape != x.shape[:2]
        ):
            raise ValueError(
                f"fit expects x, u_total, weights of shapes {shapes}, got {tuple(x.shape)}, "
                f"{tuple(u_total.shape)}, {tuple(weights.shape)}"
            )
        if noise_cov.shape != (self.action_dim, self.action_dim):
            raise ValueError(
                f"noise_cov must have shape (m, m) = {(self.action_dim, self.action_dim)}, "
                f"got {tuple(noise_cov.shape)}"
            )
        for name, value in parts:
            check_finite(name, value)
        if bool((weights < 0).any()):
            raise ValueError(f"weights must be >= 0, got a minimum of {float(weights.min()):.3g}")
        sums = weights.sum(-1, dtype=torch.float64)
        if group.size > 1:
            sums = group.sum(sums)
        tolerance = 1e-3 if weights.dtype != torch.float64 else 1e-6
        worst = float((sums - 1).abs().max())
        if worst > tolerance:
            raise ValueError(
                f"every row of weights (one per step) must sum to 1, got sums in "
                f"[{float(sums.min()):.6g}, {float(sums.max()):.6g}]; normalise them with "
                "weights / weights.sum(-1, keepdim=True)"
            )
        return x.to(dtype), u_total.to(dtype), weights.to(dtype)

    def act(self, t: int, x: torch.Tensor) -> torch.Tensor:
        """The learned controller without exploration: the command `mean`, (..., m).

        Not saturated: the task's dynamics clips what acts to ±``torque_limit``
        (docs/algorithm.md §1); ``task.saturate(policy.act(t, x))`` is the command as the
        simulated system applies it, to send to a robot of your own.
        """
        return self.mean(t, x)

    def sample(
        self, t: int, x: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """u ~ N(μ_t(x), Σ_t), shape (..., m); all randomness from ``generator``."""
        t = self._check_step_input(t, x)
        xi = torch.randn(
            (*x.shape[:-1], self.action_dim), generator=generator, dtype=x.dtype, device=x.device
        )
        return self.mean(t, x) + xi @ self.exploration_tril()[t].mT

    def exploration_tril(self) -> torch.Tensor:
        """The lower Cholesky factors of Σ, shape as ``cov``; factored once per change of Σ.

        A rollout samples every step with the same Σ_t: one batched factorisation when Σ
        changes (a fit, a load, a move) instead of one per step and call. The cache is keyed
        on the buffer's storage and in-place version counter, which every write bumps.
        """
        cov = self.cov
        if cov.is_inference():  # no version counter to key on
            return torch.linalg.cholesky(cov)
        key = (cov.data_ptr(), cov._version, cov.dtype, cov.device, cov.shape)
        cached = self.__dict__.get("_tril_cache")
        if cached is None or cached[0] != key:
            # An ordinary tensor even when first asked for inside a rollout's inference mode:
            # it is used again outside it (a fit's log-density may need it for backward).
            with torch.inference_mode(False):
                cached = (key, torch.linalg.cholesky(cov))
            self.__dict__["_tril_cache"] = cached
        return cached[1]

    @property
    def exploration_std(self) -> torch.Tensor:
        """sqrt of the diagonal of Σ_t, shape (T, m)."""
        return torch.diagonal(self.cov, dim1=-2, dim2=-1).sqrt()

    @torch.no_grad()
    def fit_exploration(self, total_cov: torch.Tensor, noise_cov: torch.Tensor) -> None:
        """Σ = total_cov − Σ_ε projected onto {Σ ⪰ min_std² I}, in place (docs/algorithm.md §2 step 5).

        Shapes: total_cov like ``cov`` (the weighted covariance of ũ around the fitted
        mean), noise_cov (m, m).
        """
        self.cov.copy_(project_psd(total_cov - noise_cov, self.min_std**2))
