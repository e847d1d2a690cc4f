"""The iLQR feedback law of a swing-up task alone, scored by the task's evaluation.

    python tools/ilqr_law.py --links 4 --torque-limit 20            # the quad link
    python tools/ilqr_law.py --links 2 --torque-limit 10            # the double link
    python tools/ilqr_law.py --links 4 --torque-limit 20 --noise-std 0.05 0.2 0.7071

`ILQR.solve` (pireps_torch/algorithms/ilqr.py) on the task's model and reward, then
``evaluate`` of the law u_t = k_t + K_t x (the mean of the policy ``policy=linear_gaussian_ilqr``
starts from) on ``--samples`` fresh rollouts under the task's control noise, seed
``--seed`` + 1000003 as the trainer's evaluations. With several ``--noise-std`` the same law
(solved at the task's σ_w = √0.5) is scored at each noise level.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from pireps_torch.algorithms.ilqr import ILQR, ilqr_policy
from pireps_torch.evaluation import evaluate
from pireps_torch.tasks import SwingUpTask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--links", type=int, default=4)
    parser.add_argument("--torque-limit", type=float, default=20.0)
    parser.add_argument("--iterations", type=int, default=200, help="iLQR backward passes")
    parser.add_argument("--reward-lead", type=int, default=0, help="ILQR's reward_lead")
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise-std", type=float, nargs="*", default=[math.sqrt(0.5)])
    args = parser.parse_args()
    task = SwingUpTask(num_links=args.links, torque_limit=args.torque_limit)
    solver = ILQR(iterations=args.iterations, reward_lead=args.reward_lead)
    start = time.perf_counter()
    solution = solver.solve(task)
    print(
        f"iLQR: {solution.iterations} passes in {time.perf_counter() - start:.1f} s, "
        f"cost {solution.costs[0]:.6g} -> {solution.costs[-1]:.6g} "
        f"(converged: {solution.converged}), max |u| {float(solution.controls.abs().max()):.3g}"
    )
    dims = {"horizon": task.horizon, "state_dim": task.state_dim, "action_dim": task.action_dim}
    policy = ilqr_policy(task=task, solver=solver, **dims)
    for noise in args.noise_std:
        scored = SwingUpTask(num_links=args.links, torque_limit=args.torque_limit, noise_std=noise)
        gen = torch.Generator().manual_seed(args.seed + 1000003)
        figures = evaluate(scored, policy, args.samples, generator=gen)
        print(
            f"sigma_w {noise:.4g}: balance error {figures['balance_error']:.4f} rad, "
            f"success {100 * figures['success_rate']:.1f}%, J {figures['pi_objective']:.4g}"
        )


if __name__ == "__main__":
    main()
