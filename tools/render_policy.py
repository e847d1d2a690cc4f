"""Draw a trained swing-up as in Fig. 2 and 6 of the paper (PNG, optionally an animated GIF).

    python tools/render_policy.py RUN_DIR [--out swing_up.png] [--gif] [--no-noise] [--seed 0]

RUN_DIR is a run's output directory (it holds ``checkpoint.pt`` and ``metrics.json``): the
policy comes from the checkpoint, the task is rebuilt from the run's resolved config. The
mean policy is run once from a random x_0, under the control noise unless ``--no-noise``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from hydra.utils import instantiate

from pireps_torch.checkpoint import load_checkpoint, load_policy
from pireps_torch.render import can_render, swing_up_figure, swing_up_frames


def run_config(run_dir: Path) -> dict:
    """The run's resolved config: from metrics.json, else from the checkpoint."""
    metrics = run_dir / "metrics.json"
    if metrics.is_file():
        return json.loads(metrics.read_text())["config"]
    return load_checkpoint(run_dir / "checkpoint.pt")["config"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, help="PNG path (default RUN_DIR/swing_up.png)")
    parser.add_argument("--gif", action="store_true", help="also write an animated GIF beside it")
    parser.add_argument(
        "--no-noise", action="store_true", help="run the mean policy without control noise"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of x_0 and the noise")
    parser.add_argument("--panels", type=str, help="e.g. '1-25,36-70' (state indices, inclusive)")
    parser.add_argument("--dpi", type=int, default=100)
    args = parser.parse_args(argv)

    config = run_config(args.run_dir)
    task = instantiate({**config["task"], "device": "cpu"})
    if not can_render(task):
        print(f"{config['task']['_target_']} cannot be drawn (no joint positions)", file=sys.stderr)
        return 2
    policy = load_policy(args.run_dir, map_location="cpu").to(task.noise_cov.dtype)
    panels = None
    if args.panels:
        panels = [tuple(int(v) for v in part.split("-")) for part in args.panels.split(",")]
    out = args.out or args.run_dir / "swing_up.png"
    generator = torch.Generator().manual_seed(args.seed)
    fig = swing_up_figure(
        task, policy, panels=panels, noise=not args.no_noise, generator=generator, dpi=args.dpi
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out}")
    if args.gif:
        from PIL import Image

        generator = torch.Generator().manual_seed(args.seed)  # the same rollout as the picture
        frames = [
            Image.fromarray(f)
            for f in swing_up_frames(task, policy, noise=not args.no_noise, generator=generator)
        ]
        gif = out.with_suffix(".gif")
        frames[0].save(
            gif,
            save_all=True,
            append_images=frames[1:],
            duration=int(1000 * task.dynamics.dt),
            loop=0,
        )
        print(f"wrote {gif}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
