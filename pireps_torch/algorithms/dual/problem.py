"""The dual problem in scale-free form: the solution type, the checks of the inputs, and
their preparation (centring, scaling, whitening, the residual values), docs/algorithm.md §2 step 4.

For values A (N,) and features φ (N, d) of one problem: with s the std of the residual
of A on φ and Ā = (residual − max)/s, the temperature in units of s is ν = 1/s + e^β
(η = s e^β ≥ 0) and the logits are z = Ā/ν − θ̃ᵀφ (`objective.py`). The features are
whitened per problem (centred, so φ̂ = 0, and decorrelated, dropping directions without
variance): that leaves the solution unchanged and makes the problem well conditioned; the
identities are checked afterwards in standardised units of the features as given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from pireps_torch.distributed import LOCAL, SampleGroup

# Range of the scale-free log-temperature β: e^β ∈ [1e-10/s, 1e8].
BETA_MAX = math.log(1e8)


@dataclass(frozen=True)
class DualSolution:
    """Weights and diagnostics for B dual problems.

    Attributes:
        weights: normalised weights w, shape (B, N), each row sums to 1.
        eta: the KL multiplier η ≥ 0, shape (B,).
        kl: KL(w‖uniform) achieved, shape (B,).
        feature_error: max_j |Σ_i w_i φ_ij − φ̂_j| / std_j, shape (B,).
        iterations: solver iterations per problem, shape (B,).
        fallback: problems whose solve failed its checks and took the fallback weights, (B,).
        bound_active: problems where η > 0 (so KL = ε is expected), shape (B,).
        log_temperature: the scale-free β of each problem (η = s e^β), shape (B,).
    """

    weights: torch.Tensor
    eta: torch.Tensor
    kl: torch.Tensor
    feature_error: torch.Tensor
    iterations: torch.Tensor
    fallback: torch.Tensor
    bound_active: torch.Tensor
    log_temperature: torch.Tensor

    @property
    def effective_sample_size(self) -> torch.Tensor:
        """1 / Σ w², shape (B,)."""
        return 1.0 / (self.weights**2).sum(dim=-1)


@dataclass(frozen=True)
class Problem:
    """A batch of dual problems in scale-free form (see the module docstring)."""

    abar: torch.Tensor  # (B, N) the values less their fit on φ, shifted ≤ 0, std 1 (or all 0)
    scale: torch.Tensor  # (B,) s, the std of that residual
    phi: torch.Tensor  # (B, N, k) whitened, centred features
    centred: torch.Tensor  # (B, N, d) the given features minus their mean
    feature_std: torch.Tensor  # (B, d)
    kl_bound: float
    # (B, N, k+2) the rows [φ, Ā, 1]: one weighted Gram matrix of it holds every moment the
    # Newton step needs; phi and abar are views into it when prepare built it.
    design: torch.Tensor | None = None
    # The samples of all processes (None: this process's N); the tensors above hold this
    # process's share of them, and every sum or max over samples goes through ``group``.
    num_samples: int | None = None
    group: SampleGroup = LOCAL

    @property
    def count(self) -> int:
        """N, the number of samples of each problem over all processes."""
        return self.abar.shape[-1] if self.num_samples is None else self.num_samples

    @property
    def beta_min(self) -> torch.Tensor:
        return torch.log(1e-10 / self.scale)

    def augmented(self) -> torch.Tensor:
        """The design rows [φ, Ā, 1], shape (B, N, k+2)."""
        if self.design is not None:
            return self.design
        return torch.cat(
            [self.phi, self.abar[..., None], torch.ones_like(self.abar)[..., None]], -1
        )

    def samples(self, index: torch.Tensor, num_samples: int | None = None) -> Problem:
        """The same problems on this process's samples ``index`` only (``num_samples`` of
        them over all processes), in the same coordinates (the whitening, centring and
        scale of the full set, so a solution carries over)."""
        design = None if self.design is None else self.design[:, index]
        k = self.phi.shape[-1]
        return Problem(
            self.abar[:, index] if design is None else design[..., k],
            self.scale,
            self.phi[:, index] if design is None else design[..., :k],
            self.centred[:, index],
            self.feature_std,
            self.kl_bound,
            design,
            num_samples,
            self.group,
        )

    def select(self, index: torch.Tensor | slice) -> Problem:
        """The sub-batch of problems ``index`` (a slice keeps views, a LongTensor copies)."""
        design = None if self.design is None else self.design[index]
        k = self.phi.shape[-1]
        return Problem(
            self.abar[index] if design is None else design[..., k],
            self.scale[index],
            self.phi[index] if design is None else design[..., :k],
            self.centred[index],
            self.feature_std[index],
            self.kl_bound,
            design,
            self.num_samples,
            self.group,
        )


class Workspace:
    """Memory for the largest arrays of a dual solve (the design rows, their column copy,
    the weighted columns of the Gram product, the logits), reused by the blocks of one `solve_dual` call and, when the caller keeps
    the workspace, by later calls: at large N a fresh array above glibc's mmap threshold
    (32 MiB) costs a page fault per 4 KiB on its first touch (docs/performance.md). The
    buffers grow to the largest request and live as long as the workspace.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, torch.Tensor] = {}

    def empty(self, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """An uninitialised contiguous tensor of ``shape`` with the dtype and device of
        ``like``, in the buffer ``name`` (replaced by a larger one when it is too small).
        A later request of the same name reuses the memory: the caller must be done with
        the earlier view."""
        numel = math.prod(shape)
        buffer = self._buffers.get(name)
        if (
            buffer is None
            or buffer.numel() < numel
            or buffer.dtype != like.dtype
            or buffer.device != like.device
        ):
            self._buffers.pop(name, None)  # free the old one before allocating the new
            buffer = like.new_empty(numel)
            self._buffers[name] = buffer
        return buffer[:numel].view(shape)


def empty(
    workspace: Workspace | None, name: str, shape: tuple[int, ...], like: torch.Tensor
) -> torch.Tensor:
    """`Workspace.empty`, or a fresh tensor without a workspace."""
    if workspace is None:
        return like.new_empty(shape)
    return workspace.empty(name, shape, like)


@dataclass(frozen=True)
class Shares:
    """How the samples of a batch are split among the processes of a group.

    Attributes:
        num_samples: N, the samples of each problem over all processes.
        offset: the global index of this process's first sample (the processes hold
            consecutive shares in rank order; only the large-N subsample uses it).
        largest: the largest share of one process.
    """

    num_samples: int
    offset: int
    largest: int


def _amax(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """x.amax(dim), −inf where the dimension is empty (a process without samples)."""
    if x.shape[dim] == 0:
        shape = list(x.shape)
        del shape[dim]
        return x.new_full(shape, -math.inf)
    return x.amax(dim=dim)


def _shape_error(values, features) -> Exception | None:
    """What is wrong with the types and shapes of the inputs, or None."""
    for name, x in (("values", values), ("features", features)):
        if x is None and name == "features":
            continue
        if not isinstance(x, torch.Tensor):
            return TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.is_complex() or x.dtype == torch.bool:
            return TypeError(f"{name} must be a real tensor (float or int), got dtype {x.dtype}")
    if values.ndim != 2:
        return ValueError(f"values must have shape (B, N), got {tuple(values.shape)}")
    if features is not None and (features.ndim != 3 or features.shape[:2] != values.shape):
        batch, n = values.shape
        return ValueError(
            f"features must have shape (B, N, d) = ({batch}, {n}, d), got {tuple(features.shape)}"
        )
    return None


def _shares(values, features, error: Exception | None, group: SampleGroup) -> Shares:
    """The split of the samples (one packed sum over the processes); every process raises
    the same way where any process's inputs are refused or the shapes disagree."""
    if group.size == 1:
        if error is not None:
            raise error
        return Shares(values.shape[1], 0, values.shape[1])
    size, rank = group.size, group.rank
    batch = n = dim = 0
    if error is None:
        batch, n = values.shape
        dim = 0 if features is None else features.shape[-1]
    device = values.device if isinstance(values, torch.Tensor) else None
    local = torch.zeros(size + 5, dtype=torch.float64, device=device)
    local[rank] = n
    local[size:] = torch.tensor([error is not None, batch, batch**2, dim, dim**2], device=device)
    counts = group.sum(local)
    if error is not None:
        raise error
    if counts[size] > 0:
        raise ValueError(f"the dual's inputs were refused on another process (rank {rank} waits)")
    for name, (total, squares) in (("B", counts[size + 1 : size + 3]), ("d", counts[size + 3 :])):
        # all P processes hold the same value iff the sum of their squares is P × mean²
        if float(squares) * size != float(total) ** 2:
            raise ValueError(
                f"the processes hold different numbers of problems or features ({name})"
            )
    shares = counts[:size]
    return Shares(int(shares.sum()), int(shares[:rank].sum()), int(shares.max()))


def validate(
    values: torch.Tensor,
    features: torch.Tensor | None,
    kl_bound: float,
    group: SampleGroup = LOCAL,
) -> tuple[torch.Tensor, torch.Tensor, Shares]:
    """The inputs checked and in float64: values (B, N_r), features (B, N_r, d) (d = 0 for
    None) of this process's share, and the split of the N samples among the processes."""
    shares = _shares(values, features, _shape_error(values, features), group)
    batch, n = values.shape
    if shares.num_samples < 2:
        raise ValueError(f"the dual needs at least 2 samples, got N = {shares.num_samples}")
    values = values.to(torch.float64)
    if features is None:
        features = values.new_zeros(batch, n, 0)
    features = features.to(torch.float64)
    bad = torch.stack([~all_finite(values), ~all_finite(features.flatten(1))])
    if group.size > 1:
        bad = group.max(bad.to(torch.float64)) > 0
    for name, rows in (("values", bad[0]), ("features", bad[1])):
        if rows.any():
            raise ValueError(
                f"{name} contain NaN or Inf in problems {rows.nonzero().flatten().tolist()}"
            )
    return values, features, shares


def prepare(
    values: torch.Tensor,
    features: torch.Tensor,
    kl_bound: float,
    overwrite: bool = False,
    group: SampleGroup = LOCAL,
    num_samples: int | None = None,
    workspace: Workspace | None = None,
) -> Problem:
    """The scale-free problems of checked float64 inputs (`validate`).

    Every sum and max over the samples goes through ``group`` (the inputs are this
    process's share of ``num_samples`` samples; None: all of them), so each process gets
    its share of the problems of all N samples (docs/algorithm.md §2 step 4). The design
    rows are written into ``workspace``'s buffer "rows" when one is given.
    """
    batch, n = values.shape
    num = n if num_samples is None else num_samples
    # max and −min of the values, (B, 2): their magnitude, and their spread below
    extremes = group.max(torch.stack([_amax(values), _amax(-values)], dim=-1))
    values, unit, extremes = _normalised_values(values, extremes)
    centred, cov = centre(features, overwrite, group, num)
    feature_std = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()
    # The design rows [φ, Ā, 1] are filled in place: φ straight from the whitening product
    # (at N = 1e5 a separate φ and a concatenation cost 0.8 GB and a pass more).
    k = centred.shape[-1]
    design = empty(workspace, "rows", (batch, n, k + 2), centred)
    phi = whiten(centred, cov, feature_std, out=design[..., :k], group=group)

    # With centred features (φ̂ = 0) the dual for A and for A − cᵀφ have the same weights
    # (θ shifts by c). Taking out the least-squares fit of A on φ first leaves the part
    # of A the features cannot explain, so θ̃ stays O(1) even where φ explains almost all
    # of A (the last steps of the swing-up) and the problem stays well conditioned.
    mean = group.sum(values.sum(dim=-1, keepdim=True)) / num
    deviation = values - mean
    # Products with a vector are written as row vector × matrix, (1, N)·(N, k) and
    # (1, k)·(k, N): MKL runs them 2-6× faster than matrix × column vector on these
    # layouts (docs/performance.md; the first form gives the same bits).
    fit = group.sum((deviation[:, None, :] @ phi).transpose(-1, -2)) / num
    # max |A − mean A| from the extremes: the same bits (rounding is monotonic and odd)
    spread = torch.maximum((extremes[:, :1] - mean).abs(), (-extremes[:, 1:] - mean).abs())[:, 0]
    # Where the values sit far from zero against their spread (an offset of 1e12 on values
    # that differ by 1e-3), A − φ·fit would round to the precision of the offset and erase
    # a residual below it in some orders of the samples and not in others; the residual is
    # taken from the deviations A − mean A there (exact: the values are close to their
    # mean). Elsewhere (every default run) the shift is 0.0, which leaves A's bits alone.
    shift = torch.where(mean.abs() > 4 * spread[:, None], mean, torch.zeros_like(mean))
    residual = (values - shift) - (fit.transpose(-1, -2) @ phi.transpose(-1, -2)).squeeze(-2)
    top = group.max(_amax(residual))[:, None]
    # the std in two passes over all samples: the mean, then the mean square about it
    centre_r = group.sum(residual.sum(dim=-1, keepdim=True)) / num
    scale = (group.sum(((residual - centre_r) ** 2).sum(dim=-1)) / num).sqrt()
    # Nothing left to explain, up to the round-off of the fit (e.g. A exactly quadratic in x,
    # or |A| ~ 1e12 explained by a feature): uniform weights are optimal. A residual at
    # round-off level would otherwise be blown up to unit spread and weigh noise.
    noise_floor = 32 * torch.finfo(torch.float64).eps * math.sqrt(phi.shape[-1] + 1) * spread
    degenerate = ~(scale > torch.clamp(noise_floor, min=1e-300))
    design[..., k] = torch.where(degenerate[:, None], 0.0, (residual - top) / scale[:, None])
    design[..., k + 1] = 1.0
    scale = torch.where(degenerate, torch.ones_like(scale), _times_power_of_two(scale, unit))
    return Problem(
        design[..., k],
        scale,
        design[..., :k],
        centred,
        feature_std,
        kl_bound,
        design,
        num_samples,
        group,
    )


# Values or features beyond this magnitude are scaled by a power of two first (exact), so
# that their squares and differences cannot overflow.
_HUGE = 2.0**500


def _exponent(magnitude: torch.Tensor) -> torch.Tensor:
    """The integer e with magnitude = m 2^e, m in [0.5, 1) (0 where magnitude is 0)."""
    return torch.frexp(magnitude).exponent.to(torch.int64)


def _times_power_of_two(x: torch.Tensor, exponent: torch.Tensor) -> torch.Tensor:
    """x 2^exponent, exact unless it under- or overflows; in two halves, so 2^1024 is never
    formed (it overflows where x 2^1024 need not)."""
    half = exponent // 2
    return torch.ldexp(torch.ldexp(x, half), exponent - half)


def _normalised_values(
    values: torch.Tensor, extremes: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The values scaled by 2^-e into (-1, 1) where they are huge (e = 0 elsewhere), e, and
    their extremes (B, 2) (max, −min over all samples) scaled alike.

    At |A| ~ 1e308 the differences A − mean A and the squares of the standard deviation
    overflow. The scale-free problem only needs A up to a factor (s absorbs it), so those
    problems are solved on A 2^-e and s is multiplied back: the same numbers as without
    the factor, where nothing overflows.
    """
    magnitude = extremes.amax(dim=-1)
    huge = magnitude > _HUGE
    exponent = torch.where(huge, _exponent(magnitude), 0)
    if bool(huge.any()):
        values = _times_power_of_two(values, -exponent[:, None])
        extremes = _times_power_of_two(extremes, -exponent[:, None])
    return values, exponent, extremes


# A feature whose first-pass mean leaves its centred samples with a mean above this many of
# their root mean squares is centred once more (below it, the error is far under the
# solver's tolerance and the second pass is skipped, so ordinary features keep their bits).
_RECENTRE = 1e-12


def centre(
    features: torch.Tensor,
    overwrite: bool,
    group: SampleGroup = LOCAL,
    num_samples: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The features less their mean, (B, N, d), and their covariance, (B, d, d), the means
    and covariance over the ``num_samples`` samples of all processes of ``group``.

    A feature with an offset far above its spread (−1e13 + O(10)) keeps the rounding error
    of its computed mean, a few ulps of the offset: its centred samples then have a mean of
    1e-3 of their spread, and which ulps depends on the order of the samples. The dual
    would match Σ w φ to that wrong mean and give order-dependent weights, so those
    features are centred a second time (the deviations are exact, and their own mean is
    computed to their precision). Constant features are left exactly zero that way.
    """
    n = features.shape[-2] if num_samples is None else num_samples
    d = features.shape[-1]

    def mean_of(x: torch.Tensor) -> torch.Tensor:
        return group.sum(x.sum(dim=-2, keepdim=True)) / n

    def moments(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Σ xᵀx / N (B, d, d) and the mean (B, 1, d) of centred x, in one reduction."""
        local = torch.cat([x.transpose(-1, -2) @ x, x.sum(dim=-2, keepdim=True)], dim=-2)
        total = group.sum(local) / n
        return total[:, :d], total[:, d:]

    mean = mean_of(features)
    if not bool(torch.isfinite(mean).all()):  # the sum overflowed: features of ~1e305
        features = _normalised_columns(features, ~torch.isfinite(mean).all(dim=-1).flatten(), group)
        overwrite = True  # a fresh copy now
        mean = mean_of(features)
    # In place when the caller gives up its features (the largest input: 0.8 GB at N = 1e5).
    centred = features.sub_(mean) if overwrite else features - mean
    cov, rest = moments(centred)  # rest: what the first pass left, (B, 1, d)
    if d == 0:
        return centred, cov
    # Squares that overflow (features of ~1e160) or underflow (spreads of ~1e-160, which
    # would leave a real feature looking constant): those problems' columns are scaled by
    # powers of two (exact; the weights do not depend on the features' units).
    diag = torch.diagonal(cov, dim1=-2, dim2=-1)
    odd = ~torch.isfinite(cov).flatten(1).all(dim=-1) | (diag < 1 / _HUGE).any(dim=-1)
    if bool(odd.any()):
        scaled = _normalised_columns(centred, odd, group)
        if scaled is not centred:
            centred = scaled
            cov, rest = moments(centred)
    rms = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()[:, None, :]
    again = rest.abs() > _RECENTRE * rms
    if bool(again.any()):
        redo = again.any(dim=-1).flatten().nonzero().squeeze(-1)
        centred[redo] -= torch.where(again[redo], rest[redo], torch.zeros_like(rest[redo]))
        cov[redo] = group.sum(centred[redo].transpose(-1, -2) @ centred[redo]) / n
    return centred, cov


def _normalised_columns(
    x: torch.Tensor, rows: torch.Tensor, group: SampleGroup = LOCAL
) -> torch.Tensor:
    """x (B, N, d) with the columns of the problems ``rows`` (B,) whose magnitude (over the
    samples of all processes) is outside [1/_HUGE, _HUGE] scaled by a power of two to
    magnitude in [0.5, 1); x itself if none is."""
    index = rows.nonzero().squeeze(-1)
    magnitude = group.max(_amax(x[index].abs(), dim=-2).clamp_min(0))  # (b, d)
    out_of_range = (magnitude > _HUGE) | ((magnitude < 1 / _HUGE) & (magnitude > 0))
    if not bool(out_of_range.any()):
        return x
    exponent = torch.where(out_of_range, _exponent(magnitude), 0)
    x = x.clone()
    x[index] = _times_power_of_two(x[index], -exponent[:, None, :])
    return x


def all_finite(x: torch.Tensor) -> torch.Tensor:
    """Whether each row of a 2-D x (B, M) is finite, shape (B,).

    One sum per row finds it (a NaN or ±Inf anywhere makes the sum non-finite; a sum is
    several times cheaper than a min/max pass at N = 1e5); only rows whose sum is not
    finite, which may also be finite values that overflow when added, are checked exactly.
    """
    if x.shape[-1] == 0:
        return torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
    finite = torch.isfinite(x.sum(dim=-1))
    if not bool(finite.all()):
        suspect = (~finite).nonzero().squeeze(-1)
        finite[suspect] = torch.isfinite(x[suspect]).all(dim=-1)
    return finite


def whiten(
    centred: torch.Tensor,
    cov: torch.Tensor,
    feature_std: torch.Tensor,
    *,
    out: torch.Tensor,
    group: SampleGroup = LOCAL,
) -> torch.Tensor:
    """φ W with W = V diag(λ^-1/2) on the directions with variance, zero elsewhere, written
    into ``out`` (B, N, d), which is returned. W is process 0's on every process (the
    eigendecomposition of the same covariance may differ in its last bits between CPUs)."""
    if centred.shape[-1] == 0:
        return out
    unit = torch.where(feature_std > 0, feature_std, torch.ones_like(feature_std))
    corr = cov / (unit[:, :, None] * unit[:, None, :])
    evals, evecs = torch.linalg.eigh(corr)
    # A direction is without variance when its eigenvalue is within eigh's round-off of
    # zero: d·eps·λ_max, the rank tolerance of numpy.linalg.matrix_rank. A larger cut would
    # leave real directions unconstrained: at relative variance 1e-10 (std 1e-5 of a
    # standardised feature, e.g. the balance steps of the quad link, where quadratic
    # features of states with spreads from 0.05 to 10 are nearly collinear) the weights
    # move it by more than the identity check's 1e-6 and the problem takes the fallback.
    rank_tolerance = centred.shape[-1] * torch.finfo(evals.dtype).eps
    keep = evals > rank_tolerance * evals.amax(dim=-1, keepdim=True).clamp_min(1e-300)
    inv_sqrt = torch.where(keep, evals.clamp_min(1e-300).rsqrt(), torch.zeros_like(evals))
    transform = evecs * inv_sqrt[:, None, :] / unit[:, :, None]
    if group.size > 1:
        transform = group.broadcast(transform)
    return torch.matmul(centred, transform, out=out)
