"""Pipeline subcommands of ``qgmg``: run, generate, stage, submit, demo."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from qgmg.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the pipeline subcommands."""
    from qgmg.pipeline import add_job_arguments
    from qgmg.resume import STAGES

    p = sub.add_parser("run", help="the whole pipeline: interactions ... evaluation, report")
    add_job_arguments(p)
    p.set_defaults(func=lambda a: _run(a, None))

    p = sub.add_parser("generate", help="the dataset: interactions, dynamics, queries, stages 1-2")
    add_job_arguments(p)
    p.set_defaults(
        func=lambda a: _run(a, ["interactions", "train_dynamics", "queries", "stage1", "stage2"])
    )

    p = sub.add_parser("stage", help="run some stages of the pipeline by name")
    p.add_argument("stages", nargs="+", choices=STAGES, metavar="STAGE", help=", ".join(STAGES))
    add_job_arguments(p)
    p.set_defaults(func=lambda a: _run(a, a.stages))

    p = sub.add_parser(
        "submit",
        help="submit a job to a Ray cluster (forwards to `ray job submit --working-dir .`)",
        description="qgmg submit [--address URL] JOB [JOB ARGS...]: e.g. "
        "qgmg submit --address http://127.0.0.1:8265 generate --preset paper --out s3://b/run",
    )
    p.add_argument("--address", default=None, help="dashboard URL (default: $RAY_ADDRESS)")
    p.add_argument("--no-wait", action="store_true", help="return once the job is submitted")
    p.add_argument("job", help="a script in jobs/ without .py, e.g. generate or pipeline")
    p.add_argument("job_args", nargs=argparse.REMAINDER, help="arguments for the job")
    p.set_defaults(func=_submit)

    p = sub.add_parser("demo", help="the main job on the local preset into runs/demo")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--preset", default="local")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=_demo)


def _run(args: argparse.Namespace, stages: list[str] | None) -> int:
    from qgmg.pipeline import run_from_args

    return run_from_args(args, stages)


def submit_command(job: str, job_args: list[str], address: str | None, wait: bool) -> list[str]:
    """The ``ray job submit`` command line for ``jobs/<job>.py``."""
    script = ROOT / "jobs" / f"{job}.py"
    if not script.exists():
        known = sorted(p.stem for p in (ROOT / "jobs").glob("*.py"))
        raise UsageError(f"no job {job!r}; expected one of {', '.join(known)}")
    ray = shutil.which("ray") or str(Path(sys.executable).with_name("ray"))
    # The virtualenv, local runs and git history never travel with the job's code.
    env = json.dumps({"excludes": [".venv", "runs", ".git", "*.png"]})
    cmd = [ray, "job", "submit", "--working-dir", str(ROOT), "--runtime-env-json", env]
    if address:
        cmd += ["--address", address]
    if not wait:
        cmd.append("--no-wait")
    return [*cmd, "--", "python", f"jobs/{job}.py", *job_args]


def _submit(args: argparse.Namespace) -> int:
    from qgmg.orchestrate import RayConnectError, token_source

    cmd = submit_command(args.job, args.job_args, args.address, not args.no_wait)
    # The job server wants the cluster's own token (Ray's token auth is on by default), which
    # only the user can give; say how before Ray refuses the submission.
    if token_source() is None:
        raise RayConnectError(
            "no Ray auth token on this machine: copy the cluster's token (`ray get-auth-token` "
            "on its head) into a file and set RAY_AUTH_TOKEN_PATH to it (docs/cluster.md, 'Ray "
            "auth token'); for a cluster started with RAY_AUTH_MODE=disabled, set that here too"
        )
    print("+", shlex.join(cmd), flush=True)
    return subprocess.call(cmd, env=os.environ.copy())


def _demo(args: argparse.Namespace) -> int:
    from qgmg.pipeline import add_job_arguments, run_from_args

    parser = argparse.ArgumentParser()
    add_job_arguments(parser)
    argv = ["--preset", args.preset, "--out", args.out]
    for o in args.overrides:
        argv += ["--set", o]
    rc = run_from_args(parser.parse_args(argv), None)
    report = Path(args.out) / "eval" / "report.md"
    if report.exists():
        print(f"\nThe demo's report: {report}\nIts plots: {report.parent / 'plots'}")
    return rc
