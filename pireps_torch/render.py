"""Pictures of a learned swing-up, as in Fig. 2 and 6 of the paper.

The arm is drawn at successive time steps, lighter colours earlier, in panels that cover
parts of the movement (the paper: steps 1–25 and 36–70 for the double link, 1–35 and 36–70
for the quad link). matplotlib's object API on the Agg canvas only (no pyplot, no global
state), so the trainer and headless tools can call it. Needs a task whose dynamics have
``joint_positions`` (the n-link swing-ups).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pireps_torch.dynamics.base import HasJointPositions
from pireps_torch.policies.base import Policy
from pireps_torch.rollout import rollout
from pireps_torch.tasks.base import HasBalanceError, Task

Panels = Sequence[tuple[int, int]]


def can_render(task: Task) -> bool:
    """Whether `swing_up_figure` can draw this task (its dynamics give joint positions)."""
    return isinstance(task.dynamics, HasJointPositions)


def default_panels(num_links: int, horizon: int) -> list[tuple[int, int]]:
    """The paper's panels as (first, last) state indices, inclusive (Fig. 2 and 6)."""
    if num_links == 2 and horizon == 70:
        return [(1, 25), (36, 70)]
    half = horizon // 2
    return [(1, half), (half + 1, horizon)]


@torch.no_grad()
def swing_up_states(
    task: Task, policy: Policy, *, noise: bool = True, generator: torch.Generator | None = None
) -> torch.Tensor:
    """One rollout of the mean policy u = μ_t(x): states x_0 … x_T, shape (T+1, n_x).

    Args:
        noise: under the control noise (as the evaluation, docs/algorithm.md §5) or without it.
        generator: draws x_0 (and the noise).
    """
    traj = rollout(task, policy, 1, generator=generator, deterministic=True, control_noise=noise)
    return traj.states[:, 0]


def _draw_arm(ax, positions: np.ndarray, first: int, last: int, cmap) -> None:
    """The arm at states first … last of ``positions`` (T+1, n+1, 2), lighter earlier."""
    steps = range(first, last + 1)
    shades = np.linspace(0.25, 1.0, len(steps))
    for shade, t in zip(shades, steps, strict=True):
        colour = cmap(shade)
        ax.plot(positions[t, :, 0], positions[t, :, 1], "-", color=colour, lw=1.6, zorder=2)
        ax.plot(positions[t, 1:, 0], positions[t, 1:, 1], "o", color=colour, ms=2.5, zorder=3)
    ax.plot([0.0], [0.0], "s", color="black", ms=5, zorder=4)


def _frame_axes(ax, reach: float, title: str) -> None:
    ax.set_xlim(-reach, reach)
    ax.set_ylim(-reach, reach)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


def swing_up_figure(
    task: Task,
    policy: Policy,
    *,
    panels: Panels | None = None,
    noise: bool = True,
    generator: torch.Generator | None = None,
    title: str | None = None,
    panel_size: float = 2.6,
    dpi: int = 100,
) -> Figure:
    """The learned swing-up as the paper draws it: one panel per range of time steps.

    Args:
        task: an n-link swing-up (`can_render`).
        policy: the trained policy; its mean command is run.
        panels: (first, last) state indices per panel, inclusive; default `default_panels`.
        noise, generator: of the rollout (`swing_up_states`).
        title: over the figure; default names the link count and the final balance RMS.

    Returns:
        A matplotlib Figure on an Agg canvas (save it with ``fig.savefig``).
    """
    if not can_render(task):
        raise TypeError(f"{type(task).__name__} has no joint positions to draw")
    states = swing_up_states(task, policy, noise=noise, generator=generator)  # (T+1, 2n)
    n = task.action_dim
    positions = task.dynamics.joint_positions(states[:, :n]).cpu().numpy()  # (T+1, n+1, 2)
    horizon = states.shape[0] - 1
    panels = list(panels or default_panels(n, horizon))
    reach = float(np.abs(positions).max()) * 1.05 + 0.1
    fig = Figure(figsize=(panel_size * len(panels), panel_size + 0.4), dpi=dpi)
    FigureCanvasAgg(fig)
    cmap = _colormap()
    for k, (first, last) in enumerate(panels):
        if not 0 <= first <= last <= horizon:
            raise ValueError(f"panel ({first}, {last}) is outside the states 0 … {horizon}")
        ax = fig.add_subplot(1, len(panels), k + 1)
        _draw_arm(ax, positions, first, last, cmap)
        _frame_axes(ax, reach, f"({chr(97 + k)}) time steps {first} to {last}")
    if title is None:
        rms = (
            float(task.balance_rms(states[:, None])[0])
            if isinstance(task, HasBalanceError)
            else float("nan")
        )
        title = f"{n}-link swing-up, mean policy{' under noise' if noise else ''}: balance RMS {rms:.3f} rad"
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def swing_up_frames(
    task: Task,
    policy: Policy,
    *,
    noise: bool = True,
    generator: torch.Generator | None = None,
    trail: int = 6,
    size: float = 3.0,
    dpi: int = 80,
) -> list[np.ndarray]:
    """One RGB frame per state for an animation: the arm now and a fading trail behind it.

    Returns:
        T+1 arrays of shape (H, W, 3), uint8.
    """
    if not can_render(task):
        raise TypeError(f"{type(task).__name__} has no joint positions to draw")
    states = swing_up_states(task, policy, noise=noise, generator=generator)
    n = task.action_dim
    positions = task.dynamics.joint_positions(states[:, :n]).cpu().numpy()
    reach = float(np.abs(positions).max()) * 1.05 + 0.1
    cmap = _colormap()
    frames = []
    for t in range(positions.shape[0]):
        fig = Figure(figsize=(size, size), dpi=dpi)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        _draw_arm(ax, positions, max(0, t - trail), t, cmap)
        _frame_axes(ax, reach, f"t = {t}")
        frames.append(figure_to_rgb(fig))
    return frames


def figure_to_rgb(fig: Figure) -> np.ndarray:
    """Render a figure to an RGB array (H, W, 3), uint8 (e.g. for TensorBoard's add_image)."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def swing_up_image(
    task: Task, policy: Policy, *, generator: torch.Generator | None = None, **kwargs
) -> np.ndarray:
    """`swing_up_figure` as an RGB array (H, W, 3), uint8: what the trainer logs."""
    return figure_to_rgb(swing_up_figure(task, policy, generator=generator, **kwargs))


def _colormap():
    return colormaps["Blues"]
