"""`GaussianPolicy`: what the Gaussian policy families share.

Each family commands u ~ N(μ_t(x), Σ_t) (a mixture: per expert) and fits Σ_t the same way,
the weighted residual covariance of the total control minus the control noise, projected
onto {Σ ⪰ min_std² I} (ALGORITHM.md §2 step 5). The base holds that, the exploration
covariance buffer, `act`, `sample`, `exploration_std`, the constructor checks and
`for_task`; a family adds its mean (`mean`, and `means` for all steps at once), its
density (`log_prob`) and its fit (`fit`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from pireps_torch.describe import SelfDescribing, plain
from pireps_torch.gaussian import project_psd, standard_normal
from pireps_torch.validation import check_positive, check_positive_int, resolve_dtype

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
        self._kw = {"dtype": resolve_dtype(dtype), "device": torch.device(device)}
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

    def act(self, t: int, x: torch.Tensor) -> torch.Tensor:
        """The learned controller without exploration: the command `mean`, (..., m).

        Not saturated: the task's dynamics clips what acts to ±``torque_limit``
        (ALGORITHM.md §1); ``task.saturate(policy.act(t, x))`` is the command as the
        simulated system applies it, to send to a robot of your own.
        """
        return self.mean(t, x)

    def sample(
        self, t: int, x: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """u ~ N(μ_t(x), Σ_t), shape (..., m); all randomness from ``generator``."""
        xi = standard_normal(
            (*x.shape[:-1], self.action_dim), generator=generator, dtype=x.dtype, device=x.device
        )
        return self.mean(t, x) + xi @ torch.linalg.cholesky(self.cov[t]).T

    @property
    def exploration_std(self) -> torch.Tensor:
        """sqrt of the diagonal of Σ_t, shape (T, m)."""
        return torch.diagonal(self.cov, dim1=-2, dim2=-1).sqrt()

    @torch.no_grad()
    def fit_exploration(self, total_cov: torch.Tensor, noise_cov: torch.Tensor) -> None:
        """Σ = total_cov − Σ_ε projected onto {Σ ⪰ min_std² I}, in place (ALGORITHM.md §2 step 5).

        Shapes: total_cov like ``cov`` (the weighted covariance of ũ around the fitted
        mean), noise_cov (m, m).
        """
        self.cov.copy_(project_psd(total_cov - noise_cov, self.min_std**2))
