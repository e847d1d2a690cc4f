"""A nominal swing-up and catch of the acrobot from hanging at rest, for the tracking-law start.

    python tools/acrobot_nominal.py --out runs/acrobot_nominal.pt [--search 6000] [--seed 0] \
        [--extra-steps 30] [--score 500]

iLQR from hanging finds only swinging-through local optima on this model (docs/robots.md),
so the catch is built backwards. A damped mechanical system run backwards in time is the
same system with the damping negated and the velocities reversed: MuJoCo's acrobot with
``dof_damping`` negated starts a hair away from upright at rest, is held at u = 0 for
``hold`` steps while it falls off the top, and is then driven down by an energy-removing
elbow law u = c · tanh(−k q̇₂) (c = ``--cap`` < 1 leaves the feedback room to act). Read
backwards, each such run is a swing-up that arrives at the top along its stable manifold and
rests there. ``--search`` random draws of (k, the direction and size of the first offset,
hold) whose first ``--window`` states stay within 0.1 m of the target are scored by how
close the run ends to hanging at rest (mod 2π, velocities weighted ½); the best is kept
(with the defaults its start is 0.11 from x̄₀) and ``--extra-steps`` states resting at the
top are appended after T (upright at rest is an equilibrium at u = 0).

The file holds ``states`` (T+E+1, n) and ``controls`` (T+E, m), the input of
``policy.trajectory`` of conf/experiment/acrobot_tracking.yaml (`tracking_policy`). With
``--score N`` the tool then evaluates that policy's law alone on N rollouts (no exploration;
without noise from x̄₀ and from x₀'s spread, and with the task's noise from both). Prints
the chosen run and the open-loop MuJoCo replay's gap.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_module

from pireps_torch.cli import build
from pireps_torch.dynamics.mujoco import resolve_model_path

OVERRIDES = ("task=acrobot", "task.nthread=1", "task.final_steps=20", "task.final_scale=30")


def reversed_runs(task, args):
    """Step 1: the best time-reversed swing-up, as forward (states (T+1, 4), controls (T,))."""
    mujoco, model = task.dynamics._mujoco, task.dynamics.model
    m = mujoco.MjModel.from_xml_path(str(resolve_model_path(task.model_file)))
    m.dof_damping[:] = -model.dof_damping
    data = mujoco.MjData(m)
    tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
    target = np.array([0.0, 0.0, 4.0])
    frame_skip, horizon = task.dynamics.frame_skip, task.horizon
    rest = task._x0.numpy()  # hanging at rest

    def run(k: float, offset: np.ndarray, hold: int):
        mujoco.mj_resetData(m, data)
        data.qpos[:] = offset
        xs, us = [np.r_[data.qpos, data.qvel]], []
        mujoco.mj_forward(m, data)
        tips = [data.site_xpos[tip].copy()]
        for j in range(horizon):
            u = 0.0 if j < hold else float(args.cap * math.tanh(-k * data.qvel[1]))
            data.ctrl[0] = u
            for _ in range(frame_skip):
                mujoco.mj_step(m, data)
            us.append(u)
            xs.append(np.r_[data.qpos, data.qvel])
            tips.append(data.site_xpos[tip].copy())
        xs, tips = np.array(xs), np.array(tips)
        wrapped = (xs[-1, :2] - rest[:2] + math.pi) % (2 * math.pi) - math.pi
        miss = float(np.sqrt((wrapped**2).sum() + 0.25 * (xs[-1, 2:] ** 2).sum()))
        top = float(np.sqrt(((tips[: args.window + 1] - target) ** 2).sum(-1).mean()))
        return miss, top, xs, np.array(us)

    rng = np.random.default_rng(args.seed)
    best = None
    for _ in range(args.search):
        k = 10 ** rng.uniform(-0.5, 1.5)
        size, angle = 10 ** rng.uniform(-9, -4), rng.uniform(0, 2 * math.pi)
        offset = size * np.array([math.cos(angle), math.sin(angle)])
        hold = int(rng.integers(8, 20))
        miss, top, _, _ = run(k, offset, hold)
        if top < 0.1 and (best is None or miss < best[0]):
            best = (miss, k, offset, hold)
    if best is None:
        raise SystemExit("no reversed run stayed near the top: raise --search")
    miss, k, offset, hold = best
    _, _, xs, us = run(k, offset, hold)
    states = xs[::-1].copy()
    states[:, 2:] *= -1
    controls = us[::-1].copy()
    shift = np.round((states[0, :2] - rest[:2]) / (2 * math.pi)) * 2 * math.pi
    states[:, :2] -= shift
    print(
        f"time reversal: k {k:.3f}, first offset {offset.tolist()}, hold {hold}: "
        f"start {np.round(states[0], 4).tolist()} ({miss:.4f} from hanging at rest)"
    )
    return torch.tensor(states), torch.tensor(controls)[:, None]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/acrobot_nominal.pt"))
    parser.add_argument("--search", type=int, default=6000, help="reversed runs drawn")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cap", type=float, default=0.85, help="|u| bound of the reversed law")
    parser.add_argument("--window", type=int, default=20, help="states that must stay at the top")
    parser.add_argument(
        "--extra-steps", type=int, default=30, help="steps resting at the top appended after T"
    )
    parser.add_argument(
        "--score",
        type=int,
        default=0,
        help="then evaluate the tracking law of +experiment=acrobot_tracking on this many "
        "rollouts: without noise from x̄₀ and from x₀'s spread, with the noise from both",
    )
    parser.add_argument("overrides", nargs="*", default=list(OVERRIDES))
    args = parser.parse_args()
    torch.set_num_threads(1)
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        task = build(compose(config_name="config", overrides=list(args.overrides)))["task"]
    start_time = time.perf_counter()
    states, controls = reversed_runs(task, args)
    # resting at the top after T (upright at rest is an equilibrium at u = 0)
    states = torch.cat((states, states[-1:].expand(args.extra_steps, -1)))
    controls = torch.cat((controls, controls.new_zeros(args.extra_steps, 1)))
    # the nominal replayed in MuJoCo from its own start agrees until the unstable top
    replay, x = [states[0]], states[:1]
    for t in range(task.horizon):
        x = task.dynamics.step(t, x, controls[t : t + 1])
        replay.append(x[0])
    gap = (torch.stack(replay) - states[: task.horizon + 1]).abs().amax(-1)
    print(
        f"MuJoCo replay of the nominal, open loop: max |Δx| {float(gap[:60].max()):.2e} over "
        f"the first 6 s, {float(gap.max()):.2e} over T (the top is unstable)"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"states": states, "controls": controls}, args.out)
    print(f"wrote {args.out} ({time.perf_counter() - start_time:.0f} s)")
    if args.score:
        score(args)


def score(args) -> None:
    """The law alone (the policy at iteration 0), the trainer's evaluation seed 1000003."""
    from hydra.utils import instantiate

    from pireps_torch.evaluation import evaluate

    overrides = ["+experiment=acrobot_tracking", f"policy.trajectory={args.out}"]
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    policy = build(cfg)["policy"]
    for noise, spread, velocity in (
        (1e-9, 0.0, 0.0),
        (1e-9, 0.05, 0.1),
        (0.05, 0.0, 0.0),
        (0.05, 0.05, 0.1),
    ):
        task = instantiate(
            cfg.task, noise_std=noise, initial_spread=spread, initial_velocity_spread=velocity
        )
        gen = torch.Generator().manual_seed(1000003)
        figures = evaluate(task, policy, args.score, generator=gen)
        print(
            f"law alone, sigma_w {noise:g}, x0 spread ±{spread} rad ±{velocity} rad/s: tip RMS "
            f"{figures['target_error']:.4f} m, success {100 * figures['success_rate']:.1f}%"
        )


if __name__ == "__main__":
    main()
