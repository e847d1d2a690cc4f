"""Model-based references for dm_control's acrobot (task=acrobot), with MuJoCo alone.

    python tools/acrobot_reference.py balance     # can linear feedback hold it upright?
    python tools/acrobot_reference.py ilqr        # what a local trajectory optimiser finds
    python tools/acrobot_reference.py closeness --run runs/acrobot_s0   # a trained policy

``balance``: the discrete-time LQR of the upright equilibrium for each control step dt and
noise σ_w (Q: the task's tip cost linearised, R = λ Σ_ε⁻¹ = dt/σ_w² at λ = 1), run from
exactly upright for 4 s under the task's control noise with ũ clipped to the ctrlrange; it
prints the tip's RMS distance over the last 2 s and the share of rollouts below the task's
0.2 m, i.e. the success rate an ideal balancing phase could reach.

``ilqr``: iLQR (finite-difference linearisations of the control step, controls squashed by
tanh into the ctrlrange) of a task cost from hanging down over the horizon, from a sinusoidal
initial control (``--amplitude``, ``--period``): the local optimum a gradient-based trajectory
optimiser reaches on the same cost. The cost mirrors RobotTask's keys: the tip (``--weight``),
velocity (``--velocity-weight``, on the last ``--velocity-steps``) and unwrapped joint
(``--joint-weight``) costs on the last ``--window`` states, × ``--final-scale`` on the last
``--final-steps``. With ``--samples``, iLQR's time-varying feedback law is then run from the
task's x_0 under the noise σ_w (``--sigma``) and scored by the success test.

    python tools/acrobot_reference.py ilqr --sigma 0.05 --iterations 300 --samples 50 \
        --window 20 --velocity-weight 2

``closeness``: how near a trained run's final mean policy gets (evaluation rollouts under the
control noise): the tip's RMS distance over the success window, its closest approach over the
whole movement, the highest tip, and the mechanical energy reached as a share of the gap
between hanging and upright at rest (MuJoCo's data.energy).
"""

from __future__ import annotations

import argparse
import os
import time

import mujoco
import numpy as np
import scipy.linalg


def _model() -> mujoco.MjModel:
    import dm_control

    path = os.path.join(os.path.dirname(dm_control.__file__), "suite", "acrobot.xml")
    return mujoco.MjModel.from_xml_path(path)


class Acrobot:
    """One control step of the acrobot: ``frame_skip`` mj_steps with the control held."""

    def __init__(self, frame_skip: int) -> None:
        self.model = _model()
        self.data = mujoco.MjData(self.model)
        self.frame_skip = frame_skip
        self.dt = frame_skip * self.model.opt.timestep

    def step(self, x: np.ndarray, u: float) -> np.ndarray:
        d = self.data
        d.qpos[:], d.qvel[:], d.ctrl[0], d.time = x[:2], x[2:], np.clip(u, -1.0, 1.0), 0.0
        for _ in range(self.frame_skip):
            mujoco.mj_step(self.model, d)
        return np.concatenate([d.qpos, d.qvel])

    def linearise(self, x: np.ndarray, u: float, eps: float = 1e-6):
        """Central differences of the control step: A (4, 4), B (4, 1)."""
        a, b = np.zeros((4, 4)), np.zeros((4, 1))
        for i in range(4):
            dx = np.zeros(4)
            dx[i] = eps
            a[:, i] = (self.step(x + dx, u) - self.step(x - dx, u)) / (2 * eps)
        b[:, 0] = (self.step(x, u + eps) - self.step(x, u - eps)) / (2 * eps)
        return a, b


def tip_residual(x: np.ndarray):
    """The tip minus the target (x, z), and its Jacobian in (shoulder, elbow)."""
    q1, q12 = x[0], x[0] + x[1]
    r = np.array([np.sin(q1) + np.sin(q12), np.cos(q1) + np.cos(q12) - 2.0])
    jac = np.array(
        [[np.cos(q1) + np.cos(q12), np.cos(q12)], [-np.sin(q1) - np.sin(q12), -np.sin(q12)]]
    )
    return r, jac


def balance(frame_skips, sigmas, weight: float, samples: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    print("| dt (s) | σ_w | LQR gain K | tip RMS, last 2 s (median) | success (< 0.2 m) |")
    print("|---|---|---|---|---|")
    for fs in frame_skips:
        sys = Acrobot(fs)
        a, b = sys.linearise(np.zeros(4), 0.0)
        _, jac = tip_residual(np.zeros(4))
        for sigma in sigmas:
            q = np.zeros((4, 4))
            q[:2, :2] = 2 * weight * jac.T @ jac + 1e-3 * np.eye(2)
            r = np.array([[sys.dt / sigma**2]])
            p = scipy.linalg.solve_discrete_are(a, b, q, r)
            gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
            x = np.zeros((samples, 4))
            errors = []
            for _ in range(round(4 / sys.dt)):
                for i in range(samples):
                    u = -gain @ x[i] + sigma / np.sqrt(sys.dt) * rng.standard_normal()
                    x[i] = sys.step(x[i], float(u[0]))
                errors.append(np.hypot(*tip_residual(x.T)[0]))
            rms = np.sqrt(np.square(errors[-round(2 / sys.dt) :]).mean(0))
            print(
                f"| {sys.dt:g} | {sigma:g} | {np.round(gain[0], 1).tolist()} | "
                f"{np.median(rms):.3f} m | {np.mean(rms < 0.2):.2f} |",
                flush=True,
            )


def ilqr(
    frame_skip: int,
    horizon: int,
    weight: float,
    window: int,
    sigma: float,
    iters: int,
    seed: int,
    velocity_weight: float = 0.0,
    joint_weight: float = 0.0,
    samples: int = 0,
    period: float = 2.5,
    amplitude: float = 0.3,
    success_time: float = 2.0,
    velocity_steps: int | None = None,
    final_steps: int = 0,
    final_scale: float = 1.0,
):
    """iLQR from hanging on the cost over the last ``window`` states; then, with ``samples``,
    the resulting time-varying feedback law under the control noise σ_w."""
    sys = Acrobot(frame_skip)
    T, R = horizon, sys.dt / sigma**2
    left = T + 1 - np.arange(T + 1)  # states from t to the end
    on = (left <= window) * np.where(left <= final_steps, final_scale, 1.0)
    moving = left <= (window if velocity_steps is None else velocity_steps)
    wp, wv, wq = weight * on, velocity_weight * on * moving, joint_weight * on

    def state_cost(t, x):
        r, jac = tip_residual(x)
        c = wp[t] * r @ r + wv[t] * x[2:] @ x[2:] + wq[t] * x[:2] @ x[:2]
        lx, lxx = np.zeros(4), np.zeros((4, 4))
        lx[:2] = 2 * wp[t] * jac.T @ r + 2 * wq[t] * x[:2]
        lx[2:] = 2 * wv[t] * x[2:]
        lxx[:2, :2] = 2 * wp[t] * jac.T @ jac + 2 * wq[t] * np.eye(2)
        lxx[2:, 2:] = 2 * wv[t] * np.eye(2)
        return c, lx, lxx

    def cost(xs, us):
        return sum(state_cost(t, xs[t])[0] for t in range(T + 1)) + 0.5 * R * np.sum(us**2)

    def roll(v, xs=None, k=None, K=None, alpha=1.0):
        out, vn = [np.array([np.pi, 0.0, 0.0, 0.0])], v.copy()
        for t in range(T):
            if k is not None:
                vn[t] = v[t] + alpha * k[t] + K[t] @ (out[t] - xs[t])
            out.append(sys.step(out[t], float(np.tanh(vn[t, 0]))))
        return np.array(out), vn

    rng = np.random.default_rng(seed)
    v = amplitude * np.sin(np.arange(T) * sys.dt * 2 * np.pi / period)[:, None]
    v = v + 0.01 * rng.standard_normal((T, 1))
    xs, v = roll(v)
    j, mu, start = cost(xs, np.tanh(v)), 1e-3, time.time()
    Ks = np.zeros((T, 1, 4))
    for _ in range(iters):
        us = np.tanh(v)
        _, vx, vxx = state_cost(T, xs[T])
        ks, Ks = np.zeros((T, 1)), np.zeros((T, 1, 4))
        for t in reversed(range(T)):
            a, b = sys.linearise(xs[t], float(us[t, 0]))
            g = 1 - us[t, 0] ** 2
            bv = b * g
            _, lx, lxx = state_cost(t, xs[t])
            qx, qu = lx + a.T @ vx, R * us[t] * g + bv.T @ vx
            qxx = lxx + a.T @ vxx @ a
            quu = R * g * g + float((bv.T @ vxx @ bv)[0, 0]) + mu
            qux = bv.T @ vxx @ a
            ks[t], Ks[t] = -qu / quu, -qux / quu
            vx = qx + (Ks[t].T * quu) @ ks[t] + Ks[t].T @ qu + qux.T @ ks[t]
            vxx = qxx + (Ks[t].T * quu) @ Ks[t] + Ks[t].T @ qux + qux.T @ Ks[t]
            vxx = 0.5 * (vxx + vxx.T)
        for alpha in (1.0, 0.5, 0.25, 0.1, 0.03, 0.01):
            xn, vn = roll(v, xs, ks, Ks, alpha)
            jn = cost(xn, np.tanh(vn))
            if jn < j:
                break
        if jn < j:
            done = (j - jn) / j < 1e-6
            xs, v, j, mu = xn, vn, jn, max(mu / 3, 1e-6)
            if done:
                break
        else:
            mu *= 10
            if mu > 1e6:
                break
    dist = np.hypot(*tip_residual(xs.T)[0])
    last = round(success_time / sys.dt)
    final = np.sqrt(np.mean(dist[-last:] ** 2))
    line = (
        f"iLQR T = {T} × {sys.dt:g} s, window {window} (velocity {velocity_steps}, × "
        f"{final_scale:g} on {final_steps}), w_p = {weight:g}, w_v = {velocity_weight:g}, w_q = {joint_weight:g}, σ_w = {sigma:g}: cost {j:.0f}, tip RMS "
        f"over the last {success_time:g} s {final:.3f} m, closest {dist.min():.2f} m at t = "
        f"{dist.argmin() * sys.dt:.1f} s ({time.time() - start:.0f} s)"
    )
    if samples:
        # the law u = tanh(v_t + K_t (x − x̄_t)) from the task's x_0 under the control noise
        x = np.array([np.pi, 0.0, 0.0, 0.0]) + rng.uniform(-1, 1, (samples, 4)) * [
            0.05,
            0.05,
            0.1,
            0.1,
        ]
        d = [np.hypot(*tip_residual(x.T)[0])]
        for t in range(T):
            u = np.tanh(v[t, 0] + (x - xs[t]) @ Ks[t, 0])
            u = u + sigma / np.sqrt(sys.dt) * rng.standard_normal(samples)
            x = np.array([sys.step(x[i], float(u[i])) for i in range(samples)])
            d.append(np.hypot(*tip_residual(x.T)[0]))
        rms = np.sqrt(np.mean(np.square(d[-last:]), 0))
        line += f"; under the noise ({samples}): RMS {rms.mean():.3f} m, success {np.mean(rms < 0.2):.2f}"
    print(line, flush=True)
    return xs, v, Ks


def closeness(run: str, samples: int, seed: int) -> None:
    import torch
    from hydra.utils import instantiate

    from pireps_torch.checkpoint import load_checkpoint, load_policy
    from pireps_torch.rollout import rollout

    config = load_checkpoint(run)["config"]
    task, policy = instantiate(config["task"]), load_policy(run)
    gen = torch.Generator().manual_seed(seed)
    traj = rollout(task, policy, samples, generator=gen, deterministic=True)
    states = traj.states.numpy()  # (T+1, N, 4)
    dist = np.hypot(*tip_residual(np.moveaxis(states, -1, 0))[0])  # (T+1, N)
    window = dist[-task.success_steps :]
    model, data = task.dynamics.model, mujoco.MjData(task.dynamics.model)

    def energy(x):
        data.qpos[:], data.qvel[:] = x[:2], x[2:4]
        mujoco.mj_forward(model, data)  # with the model's energy flag: data.energy
        return float(data.energy.sum())

    top, hang = energy(np.zeros(4)), energy(np.array([np.pi, 0.0, 0.0, 0.0]))
    e = np.array([[energy(x) for x in row] for row in states])  # (T+1, N)
    share = (e.max(0) - hang) / (top - hang)
    height = 2 + np.cos(states[..., 0]) + np.cos(states[..., 0] + states[..., 1])
    print(
        f"{run}: tip RMS over the last {task.success_steps} states {np.sqrt((window**2).mean(0)).mean():.2f} m "
        f"(best rollout {np.sqrt((window**2).mean(0)).min():.2f} m); closest approach "
        f"{dist.min(0).mean():.2f} m (best {dist.min():.2f} m); highest tip "
        f"{height.max(0).mean():.2f} m of 4; energy reached {share.mean():.0%} of the "
        f"hanging→upright gap (best {share.max():.0%}) over {samples} rollouts"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("what", choices=("balance", "ilqr", "closeness"))
    parser.add_argument("--run", help="closeness: a training run's directory")
    parser.add_argument("--frame-skips", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3])
    parser.add_argument("--frame-skip", type=int, default=10, help="ilqr's control step")
    parser.add_argument("--sigma", type=float, default=0.1, help="ilqr's σ_w (its R)")
    parser.add_argument("--weight", type=float, default=100.0)
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--window", type=int, default=101)
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--velocity-weight", type=float, default=0.0)
    parser.add_argument("--joint-weight", type=float, default=0.0)
    parser.add_argument("--velocity-steps", type=int, default=None)
    parser.add_argument("--final-steps", type=int, default=0)
    parser.add_argument("--final-scale", type=float, default=1.0)
    parser.add_argument("--period", type=float, default=2.5, help="ilqr's initial sine (s)")
    parser.add_argument("--amplitude", type=float, default=0.3)
    args = parser.parse_args()
    if args.what == "closeness":
        closeness(args.run, args.samples, args.seed)
    elif args.what == "balance":
        balance(args.frame_skips, args.sigmas, args.weight, args.samples, args.seed)
    else:
        ilqr(
            args.frame_skip,
            args.horizon,
            args.weight,
            args.window,
            args.sigma,
            args.iterations,
            args.seed,
            velocity_weight=args.velocity_weight,
            joint_weight=args.joint_weight,
            samples=args.samples,
            period=args.period,
            amplitude=args.amplitude,
            velocity_steps=args.velocity_steps,
            final_steps=args.final_steps,
            final_scale=args.final_scale,
        )


if __name__ == "__main__":
    main()
