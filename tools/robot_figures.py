"""Figures of robot-task runs: learning curves over seeds and the learned motion, rendered.

    MUJOCO_GL=egl python tools/robot_figures.py --name pusher_reach \\
        --runs runs/pusher_s0 runs/pusher_s1 runs/pusher_s2 --out docs/figures

writes ``<name>_curves.png`` (evaluation target error and success rate against iterations,
each seed and their mean), and for the first run's final policy ``<name>_motion.png`` (a
strip of frames of one evaluation rollout: the mean policy under the control noise,
docs/algorithm.md §5) and ``<name>_motion.gif``, rendered by MuJoCo's offscreen renderer (needs
OpenGL: ``MUJOCO_GL=egl`` or ``osmesa``). Prints the final figures of each run and the
wall time, as a Markdown row.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from pireps_torch.checkpoint import load_checkpoint, load_policy
from pireps_torch.rollout import rollout


def _history(run: Path) -> list[dict]:
    return json.loads((run / "metrics.json").read_text())["history"]


def curves(runs: list[Path], name: str, out: Path) -> None:
    """Target error and success rate of every evaluation, per seed and the mean."""
    fig = Figure(figsize=(9, 3.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    series = []
    for run in runs:
        rows = [r for r in _history(run) if "eval/target_error" in r]
        series.append(rows)
        its = [r["iteration"] for r in rows]
        axes[0].plot(its, [r["eval/target_error"] for r in rows], color="0.7", lw=1)
        axes[1].plot(its, [r["eval/success_rate"] for r in rows], color="0.7", lw=1)
    common = min(len(s) for s in series)
    its = [r["iteration"] for r in series[0][:common]]
    for ax, key in zip(axes, ("eval/target_error", "eval/success_rate"), strict=True):
        mean = [statistics.mean(s[i][key] for s in series) for i in range(common)]
        ax.plot(its, mean, color="C0", lw=2, label=f"mean of {len(runs)} seeds")
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("target error (RMS over the final states)")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("success rate")
    axes[1].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{name}: evaluation of the mean policy under the control noise", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / f"{name}_curves.png", dpi=110)


def _camera(mujoco, model, camera: str | None, view: list[float] | None):
    """A named camera of the model, or a free one: view = lookat x y z, distance, azimuth,
    elevation (MuJoCo's defaults without it)."""
    if camera is not None:
        return camera
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, cam)
    if view is not None:
        cam.lookat[:] = view[:3]
        cam.distance, cam.azimuth, cam.elevation = view[3:6]
    return cam


def motion(
    run: Path,
    name: str,
    out: Path,
    camera: str | None,
    view: list[float] | None,
    frames: int,
    seed: int,
) -> None:
    """Render one evaluation rollout of the run's final policy: a strip and a GIF."""
    import mujoco

    config = load_checkpoint(run)["config"]
    task = instantiate(config["task"])
    policy = load_policy(run)
    traj = rollout(
        task, policy, 1, generator=torch.Generator().manual_seed(seed), deterministic=True
    )
    states = traj.states[:, 0].numpy()  # (T+1, n)
    dyn = task.dynamics
    model, data = dyn.model, mujoco.MjData(dyn.model)
    renderer = mujoco.Renderer(model, 320, 320)
    cam = _camera(mujoco, model, camera, view)
    target = None
    if task.end_effector is not None:
        points = task._kinematics(traj.states[-1:, 0])[0]  # (k, 3)
        goal = points[1] if points.shape[0] > 1 else task._target_point
        target = (goal + task._offset).numpy()
    images = []
    for x in states:
        data.qpos[:] = x[: dyn.nq]
        data.qvel[:] = x[dyn.nq : dyn.nq + dyn.nv]
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=cam)
        if target is not None:  # a small green ball at the target
            scene = renderer.scene
            if scene.ngeom < scene.maxgeom:
                mujoco.mjv_initGeom(
                    scene.geoms[scene.ngeom],
                    mujoco.mjtGeom.mjGEOM_SPHERE,
                    np.array([0.03, 0, 0]),
                    target,
                    np.eye(3).ravel(),
                    np.array([0.1, 0.9, 0.2, 0.8], dtype=np.float32),
                )
                scene.ngeom += 1
        images.append(renderer.render().copy())
    picks = np.linspace(0, len(images) - 1, frames).round().astype(int)
    strip = np.concatenate([images[i] for i in picks], axis=1)
    Image.fromarray(strip).save(out / f"{name}_motion.png")
    gif = [Image.fromarray(images[i]) for i in range(0, len(images), 1)]
    gif[0].save(
        out / f"{name}_motion.gif",
        save_all=True,
        append_images=gif[1:],
        duration=int(1000 * dyn.dt),
        loop=0,
    )
    steps = ", ".join(f"t = {i * dyn.dt:.1f} s" for i in picks)
    print(f"{name}: motion strip at {steps}; {task.metrics(traj)}")


def summary(runs: list[Path], name: str) -> None:
    """The final evaluation of each seed and the wall time, as a Markdown row."""
    finals, walls = [], []
    for run in runs:
        metrics = json.loads((run / "metrics.json").read_text())
        finals.append(metrics["final"])
        walls.append(metrics.get("wall_time_total_s", metrics["wall_time_s"]))
    success = ", ".join(f"{f['eval/success_rate']:.2f}" for f in finals)
    error = ", ".join(f"{f['eval/target_error']:.3g}" for f in finals)
    print(
        f"| {name} | success {success} | target error {error} | wall "
        f"{', '.join(f'{w / 60:.0f}' for w in walls)} min |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", nargs="+", type=Path, required=True)
    parser.add_argument("--name", required=True)
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    parser.add_argument("--camera", default=None, help="a camera of the model (default: free)")
    parser.add_argument(
        "--view",
        type=float,
        nargs=6,
        default=None,
        metavar=("X", "Y", "Z", "DIST", "AZIM", "ELEV"),
        help="a free camera",
    )
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-render", action="store_true")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    curves(args.runs, args.name, args.out)
    summary(args.runs, args.name)
    if not args.no_render:
        motion(args.runs[0], args.name, args.out, args.camera, args.view, args.frames, args.seed)


if __name__ == "__main__":
    main()
