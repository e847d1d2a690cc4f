"""Hostile inputs against ``pireps-train``: bad configs, tampered checkpoints, faults.

Each case prints one row: the input, what the user saw (exit code, the first line of the
message) and what was kept, and whether it held (a clean message with the expected exit code,
nothing written that should not be). Config and checkpoint cases run the command line's own
validation callback in this process (what ``pireps-train`` runs before Hydra creates a
directory, with the same exit code and message); faults (SIGKILL, disk full, read-only
directories, concurrent runs) run real ``pireps-train`` processes. Disk full and read-only
cases mount small tmpfs file systems and need root; they are skipped otherwise.

    python tools/red_team.py --out /tmp/red_team [--markdown table.md]
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

LQ = [
    "task=linear_quadratic",
    "task.horizon=12",
    "algorithm.num_samples=48",
    "eval_samples=16",
    "eval_every=3",
    "progress=false",
]
ROWS: list[dict] = []


def snapshot(path: Path) -> dict[str, str] | None:
    """Every file under ``path`` with its hash (None: ``path`` does not exist)."""
    if not path.exists():
        return None
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()[:12]
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def record(case: str, rc: int | None, message: str, kept: str, held: bool) -> None:
    ROWS.append({"input": case, "exit": rc, "message": message, "kept": kept, "held": held})
    print(f"{'held' if held else 'FAIL'} | {case} | {rc} | {message[:150]} | {kept}", flush=True)


def said(r: subprocess.CompletedProcess) -> str:
    """The line a user reads first: the outcome (Hydra's log goes to stdout, refusals to stderr)."""
    return first_message(r.stderr + "\n" + r.stdout)


def first_message(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    for ln in lines:
        keys = (
            "invalid configuration",
            "training failed",
            "Traceback",
            "finished",
            "nothing to do",
        )
        if any(k in ln for k in keys):
            return re.sub(r"^\[[^]]*\]\[[^]]*\]\[[^]]*\] - ", "", ln).strip()
    return lines[-1].strip() if lines else ""


def validate_in_process(overrides: list[str]) -> tuple[int, str]:
    """The command line's validation callback on ``overrides``: (exit code, stderr)."""
    from hydra import compose, initialize_config_module

    from pireps_torch.cli import ValidateConfig
    from pireps_torch.training.resources import release_directory

    err = io.StringIO()
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        try:
            cfg = compose(config_name="config", overrides=overrides, return_hydra_config=True)
        except Exception as e:  # noqa: BLE001 - Hydra refuses the command line itself: exit 1, its message
            return 1, f"{type(e).__name__}: {e}"
        from hydra.core.hydra_config import HydraConfig

        HydraConfig.instance().set_config(cfg)
        code = 0
        with contextlib.redirect_stderr(err):
            try:
                ValidateConfig().on_run_start(config=cfg)
            except SystemExit as e:
                code = int(e.code)
            except Exception as e:  # noqa: BLE001 - Hydra would turn this into a warning and run on
                return -1, f"Traceback: {type(e).__name__}: {e}"
        if code == 0:
            release_directory(str(cfg.hydra.run.dir))
    return code, err.getvalue()


def cli(args: list[str], timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "pireps_torch.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        **kw,
    )


def config_case(out: Path, name: str, overrides: list[str], expect: int = 2) -> None:
    run_dir = out / "config" / name
    base = [
        o for o in LQ if not (o.startswith("algorithm.") and "algorithm=" in " ".join(overrides))
    ]
    rc, stderr = validate_in_process(
        [*base, "iterations=4", f"hydra.run.dir={run_dir}", *overrides]
    )
    msg = first_message(stderr)
    created = run_dir.exists()
    kept = "no directory created" if not created else "directory created"
    held = rc == expect and "Traceback" not in stderr and not created
    record(" ".join(overrides), rc, msg, kept, held)


def tamper_case(
    out: Path,
    base: Path,
    name: str,
    change: Callable[[dict], None],
    *,
    iterations: int = 8,
    raw: Callable[[Path], None] | None = None,
) -> None:
    run_dir = out / "ckpt" / re.sub(r"[^\w.-]+", "_", name)
    shutil.copytree(base, run_dir)
    path = run_dir / "checkpoint.pt"
    if raw is not None:
        raw(path)
    else:
        payload = torch.load(path, weights_only=True)
        change(payload)
        torch.save(payload, path)
    before = snapshot(run_dir)
    rc, stderr = validate_in_process([*LQ, f"iterations={iterations}", f"resume={run_dir}"])
    msg = first_message(stderr)
    same = snapshot(run_dir) == before
    names_file = str(path) in msg or str(run_dir) in msg
    held = rc == 2 and "Traceback" not in stderr and same and names_file
    record(f"checkpoint: {name}", rc, msg, "run directory unchanged" if same else "CHANGED", held)
    from pireps_torch.checkpoint import CheckpointError, load_policy

    if raw is None and name.startswith("policy_state"):
        try:
            load_policy(run_dir)
            record(f"load_policy, checkpoint: {name}", 0, "loaded", "-", False)
        except CheckpointError as e:
            record(
                f"load_policy, checkpoint: {name}",
                "CheckpointError",
                str(e),
                "-",
                str(path) in str(e),
            )


def set_in(key: str, value):
    def change(p):
        node = p
        *parents, last = key.split(".")
        for k in parents:
            node = node[k]
        node[last] = value

    return change


def delete(key: str):
    def change(p):
        node = p
        *parents, last = key.split(".")
        for k in parents:
            node = node[k]
        del node[last]

    return change


def checkpoint_cases(out: Path, base: Path) -> None:
    def cov(fn):
        def change(p):
            c = p["policy_state"]["cov"].clone()
            fn(c)
            p["policy_state"]["cov"] = c

        return change

    cases = {
        "iteration=-4": set_in("iteration", -4),
        "iteration=1.5": set_in("iteration", 1.5),
        "iteration='3'": set_in("iteration", "3"),
        "iteration=True": set_in("iteration", True),
        "iteration=10**9 (past iterations)": set_in("iteration", 10**9),
        "iteration=5 (history stops at 3)": set_in("iteration", 5),
        "config removed": delete("config"),
        "config a string": set_in("config", "kl_bound=0.9"),
        "config with another kl_bound": set_in("config.algorithm.kl_bound", 0.5),
        "config with another seed": set_in("config.seed", 7),
        "format changed": set_in("format", "other/2"),
        "policy_class another family": set_in("policy_class", "pireps_torch.policies.MLPPolicy"),
        "policy_class os.system": set_in("policy_class", "os.system"),
        "policy_class an int": set_in("policy_class", 3),
        "policy_kwargs a list": set_in("policy_kwargs", [1, 2]),
        "policy_state not a dict": set_in("policy_state", [torch.zeros(2)]),
        "policy_state cov NaN": cov(lambda c: c.__setitem__((0, 0, 0), float("nan"))),
        "policy_state cov Inf": cov(lambda c: c.__setitem__((3, 0, 0), float("inf"))),
        "policy_state cov negative definite": cov(lambda c: c.mul_(-1)),
        "policy_state cov singular": cov(lambda c: c.zero_()),
        "policy_state cov asymmetric": cov(
            lambda c: c[..., 0, -1].add_(0.5) if c.shape[-1] > 1 else c.mul_(-1)
        ),
        "policy_state gain NaN": lambda p: (
            p["policy_state"]["gain"].view(-1)[0].fill_(float("nan"))
        ),
        "policy_state gain wrong shape": lambda p: p["policy_state"].__setitem__(
            "gain", torch.zeros(3, 1, 1, dtype=torch.float64)
        ),
        "policy_state gain float32": lambda p: p["policy_state"].__setitem__(
            "gain", p["policy_state"]["gain"].float()
        ),
        "policy_state gain int64": lambda p: p["policy_state"].__setitem__(
            "gain", p["policy_state"]["gain"].long()
        ),
        "policy_state an extra entry": lambda p: p["policy_state"].__setitem__(
            "evil", torch.zeros(1)
        ),
        "policy_state offset missing": lambda p: p["policy_state"].pop("offset"),
        "rng removed": delete("rng"),
        "rng a string": set_in("rng", "seed"),
        "rng.train truncated": lambda p: p["rng"].__setitem__("train", p["rng"]["train"][:100]),
        "rng.train float": lambda p: p["rng"].__setitem__("train", p["rng"]["train"].double()),
        "rng.eval missing": lambda p: p["rng"].pop("eval"),
        "rng.eval an int": lambda p: p["rng"].__setitem__("eval", 5),
        "history a dict": set_in("history", {"0": 1}),
        "history empty": set_in("history", []),
        "history row missing": lambda p: p["history"].pop(1),
        "history rows swapped": lambda p: p["history"].reverse(),
        "history value a string": lambda p: p["history"][1].__setitem__("train/return", "high"),
        "history row a list": lambda p: p["history"].__setitem__(1, [1, 2]),
        "algorithm_state a string": set_in("algorithm_state", "state"),
        "algorithm_state wrong field": set_in("algorithm_state", {"bogus": 1}),
        "algorithm_state NaN": set_in("algorithm_state", {"dual_fallbacks": float("nan")}),
        "resumed_from a string": set_in("resumed_from", "x"),
        "resumed_from past the iteration": set_in("resumed_from", [99]),
        "elapsed_s negative": set_in("elapsed_s", -1.0),
        "elapsed_s NaN": set_in("elapsed_s", float("nan")),
        "elapsed_s a string": set_in("elapsed_s", "1h"),
    }
    for name, change in cases.items():
        tamper_case(out, base, name, change)

    class Evil:
        def __reduce__(self):
            return (os.system, ("touch /tmp/red_team_pwned",))

    raw_cases = {
        "file truncated": lambda p: p.write_bytes(p.read_bytes()[:500]),
        "file empty": lambda p: p.write_bytes(b""),
        "file is JSON": lambda p: p.write_text("{}"),
        "file holds a pickled object": lambda p: torch.save({"x": Evil()}, p),
        "file holds a list": lambda p: torch.save([1, 2], p),
        "checkpoint.pt is a directory": lambda p: (p.unlink(), p.mkdir()),
    }
    for name, raw in raw_cases.items():
        tamper_case(out, base, name, lambda p: None, raw=raw)
    if Path("/tmp/red_team_pwned").exists():
        record("pickled object ran code", None, "/tmp/red_team_pwned exists", "-", False)


def config_cases(out: Path) -> None:
    cases = {
        "kl_neg": ["algorithm.kl_bound=-1"],
        "kl_nan": ["algorithm.kl_bound=nan"],
        "kl_inf": ["algorithm.kl_bound=inf"],
        "kl_str": ["algorithm.kl_bound=abc"],
        "n0": ["algorithm.num_samples=0"],
        "n1": ["algorithm.num_samples=1"],
        "nfloat": ["algorithm.num_samples=1.5"],
        "nneg": ["algorithm.num_samples=-3"],
        "nhuge": ["algorithm.num_samples=1000000000"],
        "evhuge": ["eval_samples=10000000000"],
        "mbhuge": ["algorithm=pireps_model_based", "algorithm.pireps.num_samples=2000000000"],
        "it0": ["iterations=0"],
        "itneg": ["iterations=-1"],
        "itfloat": ["iterations=1.5"],
        "itbool": ["iterations=true"],
        "ev0": ["eval_every=0"],
        "es0": ["eval_samples=0"],
        "ck0": ["checkpoint_every=0"],
        "seedneg": ["seed=-1"],
        "seedfloat": ["seed=1.5"],
        "progress": ["progress=maybe"],
        "dtype": ["dtype=float16"],
        "cuda": ["device=cuda"],
        "tpu": ["device=tpu"],
        "h0": ["task.horizon=0"],
        "dt": ["task.dt=-1"],
        "unknown": ["+algorithm.klbound=0.5"],
        "target": ["algorithm._target_=nope.Nope"],
        "ossystem": ["policy._target_=os.system"],
        "phorizon": ["+policy.horizon=5"],
        "openloop": ["algorithm=pi2_open_loop", "policy=linear_gaussian"],
        "weighting": ["algorithm.weighting=bogus"],
        "resume_empty": ["resume=''"],
        "resume_missing": ["resume=/nonexistent/run"],
        "policy_dtype": ["++policy.dtype=float32"],
        "hugehorizon": ["task.horizon=100000000"],
    }
    for name, overrides in cases.items():
        config_case(out, name, overrides, expect=2)


def fresh_run(run_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    return cli([*LQ, "iterations=6", "checkpoint_every=3", f"hydra.run.dir={run_dir}", *extra])


def reference_policy(out: Path) -> dict:
    from hydra import compose, initialize_config_module

    from pireps_torch.cli import make_trainer

    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=[*LQ, "iterations=30", "checkpoint_every=3", "eval_every=10"],
        )
    make_trainer(cfg, out / "reference").run()
    return torch.load(out / "reference" / "checkpoint.pt", weights_only=True)["policy_state"]


def kill_cases(out: Path, reference: dict, count: int, seed: int) -> None:
    rng = random.Random(seed)
    overrides = [*LQ, "checkpoint_every=3", "eval_every=10"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    for k in range(count):
        run_dir = out / "kill" / str(k)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pireps_torch.cli",
                *overrides,
                "iterations=30",
                f"hydra.run.dir={run_dir}",
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        # a random moment: before the directory exists, while writing, between checkpoints
        while not (run_dir / ".lock").exists() and proc.poll() is None:
            time.sleep(0.002)
        time.sleep(rng.uniform(0.0, 1.5))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        at = (
            torch.load(run_dir / "checkpoint.pt", weights_only=True)["iteration"]
            if (run_dir / "checkpoint.pt").exists()
            else None
        )
        temps = sorted(p.name for p in run_dir.rglob("*.tmp"))
        resumed = cli([*overrides, "iterations=30", f"hydra.run.dir={run_dir}"])  # resume=auto
        final = torch.load(run_dir / "checkpoint.pt", weights_only=True)["policy_state"]
        same = all(torch.equal(final[n], reference[n]) for n in reference)
        msg = said(resumed)
        held = resumed.returncode == 0 and same and not temps
        record(
            f"SIGKILL after {'no checkpoint' if at is None else f'checkpoint {at}'} "
            f"(exit {proc.returncode}), then the same command",
            resumed.returncode,
            msg,
            f"final policy {'bit-identical' if same else 'DIFFERS'}; temp files left by the kill: {temps or 'none'}",
            held,
        )


def mount_tmpfs(path: Path, size: str, readonly: bool = False) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if readonly else "")
    return subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)]).returncode == 0


def disk_cases(out: Path, base: Path) -> None:
    for size in ("40k", "120k"):
        mnt = out / f"full_{size}"
        if not mount_tmpfs(mnt, size):
            record(f"disk full ({size} file system)", None, "skipped: cannot mount", "-", True)
            continue
        try:
            r = cli([*LQ, "iterations=200", "checkpoint_every=3", f"hydra.run.dir={mnt}/run"])
            run_dir = mnt / "run"
            temps = sorted(p.name for p in run_dir.rglob("*.tmp")) if run_dir.exists() else []
            status = "?"
            with contextlib.suppress(Exception):
                status = json.loads((run_dir / "metrics.json").read_text())["status"]
            ckpt = None
            with contextlib.suppress(Exception):
                ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)["iteration"]
            msg = said(r)
            held = (
                r.returncode == 3
                and "disk full" in msg
                and not temps
                and "Traceback" not in r.stderr
            )
            held = held and status == "failed"
            kept_copy = out / f"kept_{size}"
            if run_dir.exists():
                shutil.copytree(run_dir, kept_copy, dirs_exist_ok=True)
            record(
                f"disk full ({size} file system, 200 iterations)",
                r.returncode,
                msg,
                f"checkpoint of iteration {ckpt}; metrics.json status {status}; temp files: {temps or 'none'}",
                held,
            )
            if ckpt is not None:  # the kept checkpoint resumes once there is space
                lock = kept_copy / ".lock"
                r = cli([*LQ, "iterations=200", "checkpoint_every=3", f"resume={kept_copy}"])
                msg = said(r)
                record(
                    f"resume the run of the full disk ({size}) where there is space",
                    r.returncode,
                    msg,
                    f"lock file {'reused' if lock.exists() else 'absent'}",
                    r.returncode == 0 and f"resumed from iteration {ckpt}" in msg,
                )
        finally:
            subprocess.run(["umount", str(mnt)], capture_output=True)

    mnt = out / "ro"
    if mount_tmpfs(mnt, "64k", readonly=True):
        try:
            r = fresh_run(mnt / "run")
            msg = said(r)
            record(
                "hydra.run.dir inside a read-only file system",
                r.returncode,
                msg,
                "nothing written" if not (mnt / "run").exists() else "WRITTEN",
                r.returncode == 2 and "not writable" in msg and "Traceback" not in r.stderr,
            )
            r = cli([*LQ, "iterations=4"], cwd=mnt)
            msg = said(r)
            record(
                "default outputs/ in a read-only working directory",
                r.returncode,
                msg,
                "nothing written" if not any(mnt.iterdir()) else "WRITTEN",
                r.returncode == 2 and "not writable" in msg and "Traceback" not in r.stderr,
            )
        finally:
            subprocess.run(["umount", str(mnt)], capture_output=True)
    blocker = out / "a_file"
    blocker.write_text("x")
    r = fresh_run(blocker / "run")
    msg = said(r)
    record(
        "hydra.run.dir under a regular file",
        r.returncode,
        msg,
        "file unchanged" if blocker.read_text() == "x" else "CHANGED",
        r.returncode == 2 and "not writable" in msg and "Traceback" not in r.stderr,
    )


def concurrent_cases(out: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    run_dir = out / "busy"
    first = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pireps_torch.cli",
            *LQ,
            "iterations=100000",
            "checkpoint_every=3",
            f"hydra.run.dir={run_dir}",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        while not (run_dir / "checkpoint.pt").exists():
            time.sleep(0.01)
        os.kill(first.pid, signal.SIGSTOP)  # hold it still so the directory can be compared
        before = snapshot(run_dir)
        for extra, name in (
            ([], "the same command"),
            (["resume=null"], "resume=null"),
            ([f"resume={run_dir}"], "resume=<that dir>"),
            (["seed=5"], "another seed"),
        ):
            r = cli([*LQ, "iterations=100000", f"hydra.run.dir={run_dir}", *extra])
            msg = said(r)
            same = snapshot(run_dir) == before
            record(
                f"second pireps-train into a running run's directory ({name})",
                r.returncode,
                msg,
                "directory untouched" if same else "CHANGED",
                r.returncode == 2 and "in use by another run" in msg and same,
            )
        os.kill(first.pid, signal.SIGCONT)
        first.send_signal(signal.SIGKILL)
        first.wait()
        r = cli([*LQ, "iterations=6", "checkpoint_every=3", f"hydra.run.dir={run_dir}"])
        msg = said(r)
        record(
            "after the holder is killed (its .lock left on disk), the same command",
            r.returncode,
            msg,
            "resumed in place",
            r.returncode == 0,
        )
    finally:
        with contextlib.suppress(ProcessLookupError):
            first.kill()
    # two started at the same moment
    run_dir = out / "race"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pireps_torch.cli",
                *LQ,
                "iterations=6",
                "checkpoint_every=3",
                f"hydra.run.dir={run_dir}",
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    results = [(p.wait(), p.stderr.read()) for p in procs]
    codes = sorted(c for c, _ in results)
    msg = next((first_message(e) for c, e in results if c != 0), "")
    payload = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    temps = sorted(p.name for p in run_dir.rglob("*.tmp"))
    ok = codes in ([0, 0], [0, 2]) and payload["iteration"] == 6 and not temps
    record(
        "two pireps-train started together into one directory",
        codes,
        msg or "both completed (one after the other)",
        f"checkpoint of iteration {payload['iteration']}, temp files: {temps or 'none'}",
        ok,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--kills", type=int, default=8)
    parser.add_argument("--markdown", type=Path)
    parser.add_argument("--only", default="config,ckpt,kill,disk,busy")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    only = args.only.split(",")
    base = args.out / "base"
    if not base.exists():
        r = fresh_run(base)
        assert r.returncode == 0, r.stderr
    if "config" in only:
        config_cases(args.out)
    if "ckpt" in only:
        checkpoint_cases(args.out, base)
    if "busy" in only:
        concurrent_cases(args.out)
    if "disk" in only:
        disk_cases(args.out, base)
    if "kill" in only:
        kill_cases(args.out, reference_policy(args.out), args.kills, seed=0)
    held = sum(r["held"] for r in ROWS)
    print(f"{len(ROWS)} inputs: {held} held, {len(ROWS) - held} did not")
    if args.markdown:
        lines = [
            "| # | input | exit | what the user saw | what was kept | held |",
            "|---|---|---|---|---|---|",
        ]
        for i, r in enumerate(ROWS, 1):
            m = r["message"].replace("|", "\\|")[:220]
            lines.append(
                f"| {i} | {r['input']} | {r['exit']} | {m} | {r['kept']} | {'yes' if r['held'] else 'NO'} |"
            )
        args.markdown.write_text("\n".join(lines) + "\n")
    sys.exit(0 if held == len(ROWS) else 1)


if __name__ == "__main__":
    main()
