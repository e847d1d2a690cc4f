"""Agreement of the torch-native rigid-body dynamics with MuJoCo: the table of docs/robots.md.

    python tools/rbd_agreement.py [--states 1000]

For the models of tests/test_rigid_body.py (the n-link chain as MJCF, gymnasium's Pusher arm,
a URDF chain and its MJCF twin), the worst relative q̈ difference, max |Δq̈| / max |q̈| per
state, from mj_forward (contacts and joint limits disabled) and from the other references,
float64, at random states and controls. Needs mujoco and gymnasium.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_rigid_body as models

from pireps_torch.dynamics.rigid_body import RigidBodyDynamics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=1000)
    num = parser.parse_args().states
    import gymnasium
    import mujoco

    folder = Path(tempfile.mkdtemp(prefix="rbd-agreement-"))
    err = models._relative_error
    print("| model | vs mj_forward | vs the other reference |\n|---|---|---|")
    for links in (2, 4):
        path = models._write(folder, f"chain{links}.xml", models.chain_mjcf(links))
        dynamics = RigidBodyDynamics(path=path, dt=0.066)
        q, qd, u = models._states(dynamics, num)
        ours = dynamics.forward_dynamics(q, qd, u).numpy()
        pendulum = models._pendulum(links)
        analytic = pendulum.forward_dynamics(q, qd, pendulum.saturate(u)).numpy()
        reference = models._mujoco_qacc(mujoco, path, q, qd, u)
        print(
            f"| chain, {links} links | {err(ours, reference):.1e} | NLinkPendulum: {err(ours, analytic):.1e} |"
        )
    pusher = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "pusher_v5.xml"
    gravity = (0.4, -0.3, -9.81)
    dynamics = RigidBodyDynamics(path=pusher, dt=0.05, gravity=gravity)
    q, qd, u = models._states(dynamics, num)
    reference = models._mujoco_qacc(mujoco, str(pusher), q, qd, u, gravity=gravity)
    print(
        f"| Pusher, {dynamics.num_joints} DoF | {err(dynamics.forward_dynamics(q, qd, u).numpy(), reference):.1e} | – |"
    )
    urdf = RigidBodyDynamics(path=models._write(folder, "chain.urdf", models.URDF), dt=0.05)
    twin_path = models._write(folder, "twin.xml", models.URDF_TWIN)
    q, qd, u = models._states(urdf, num, seed=2)
    ours = urdf.forward_dynamics(q, qd, u).numpy()
    twin = RigidBodyDynamics(path=twin_path, dt=0.05).forward_dynamics(q, qd, u).numpy()
    low, high = urdf.model.ctrl_range[:, 0], urdf.model.ctrl_range[:, 1]
    applied = torch.minimum(torch.maximum(u, low), high)
    direct = models._mujoco_qacc(
        mujoco, str(folder / "chain.urdf"), q, qd, u, gravity=(0, 0, -9.81), applied=applied
    )
    print(
        f"| URDF chain | twin: {err(ours, models._mujoco_qacc(mujoco, twin_path, q, qd, u)):.1e}; "
        f"MuJoCo's URDF import: {err(ours, direct):.1e} | the twin through our MJCF reader: "
        f"{err(ours, twin):.1e} |"
    )


if __name__ == "__main__":
    main()
