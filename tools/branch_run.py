"""Copy a run directory and change its algorithm's settings, so that resuming the copy
continues the same training from its checkpoint under other settings.

    python tools/branch_run.py <run dir> <new dir> algorithm.pooling_switch=151 ...
    pireps-train <the run's overrides, changed as above> iterations=200 resume=<new dir>

For screening options that act late in a run (a pooling switch, a schedule's end) without
rerunning the shared first iterations: the continued copy is the run that had the new settings
from the start, as long as they change nothing before the checkpoint's iteration (the
tool does not check that). Only ``algorithm.*`` keys of the saved config may be changed; the
values are parsed as YAML (``null``, ``true``, numbers).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import torch
import yaml


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("new_dir", type=Path)
    parser.add_argument("overrides", nargs="*", help="algorithm.KEY=VALUE")
    args = parser.parse_args()
    if args.new_dir.exists():
        raise SystemExit(f"{args.new_dir} exists already")
    shutil.copytree(args.run_dir, args.new_dir)
    path = args.new_dir / "checkpoint.pt"
    payload = torch.load(path, weights_only=True)
    algorithm = payload["config"]["algorithm"]
    for override in args.overrides:
        key, sep, value = override.partition("=")
        name = key.removeprefix("algorithm.")
        if not sep or name == key or name not in algorithm:
            raise SystemExit(
                f"expected algorithm.KEY=VALUE with a key of the saved config, got {override!r}"
            )
        algorithm[name] = yaml.safe_load(value)
        description = payload.get("algorithm", {}).get("kwargs", {})
        if name in description:  # the saved description of the algorithm, kept in step
            description[name] = algorithm[name]
    torch.save(payload, path)
    print(f"{args.new_dir}: checkpoint at iteration {payload['iteration']}, algorithm {algorithm}")


if __name__ == "__main__":
    main()
