"""`ray job submit` against a head node this test starts on 127.0.0.1 (and stops again).

The head, the submission and the job run as on a machine that never ran Ray: an empty home
directory, and the auth token (Ray's token authentication is on by default) in a file of the
test's own that RAY_AUTH_TOKEN_PATH names. None of them may write to the home directory.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from servers import free_ports, kill_processes_mentioning, ray_token

from qgmg.commands import submit_command
from qgmg.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def fresh_machine_env(root: Path) -> tuple[dict[str, str], Path]:
    """This process's environment as on a machine that never ran Ray: HOME an empty folder
    under ``root``, no RAY_* variable but RAY_AUTH_TOKEN_PATH, naming a new token under ``root``.
    Returns the environment and the home folder."""
    home = root / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(
        ray_token(root), HOME=str(home), PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"
    )
    return env, home


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """A Ray head with a dashboard (job server) on 127.0.0.1, on free ports, with 2 CPUs; yields
    its address, the environment to talk to it in, and that environment's home folder."""
    temp = Path("/tmp") / f"qgmg-raytest-{os.getpid()}"  # short: Ray's socket paths are limited
    gcs, dash, client, mgr, obj, agent = named = free_ports(6)
    # Ray's worker ports are a window of 200: it must hold none of the named ports above.
    w0 = next(
        w for w in free_ports(20) if w + 200 <= 65535 and not any(w < p <= w + 200 for p in named)
    )
    env, home = fresh_machine_env(tmp_path_factory.mktemp("machine"))
    cmd = [
        str(BIN / "ray"),
        "start",
        "--head",
        "--node-ip-address=127.0.0.1",
        f"--port={gcs}",
        "--dashboard-host=127.0.0.1",
        f"--dashboard-port={dash}",
        f"--ray-client-server-port={client}",
        f"--node-manager-port={mgr}",
        f"--object-manager-port={obj}",
        f"--dashboard-agent-listen-port={agent}",  # its default, 52365, could fall in the window
        f"--min-worker-port={w0 + 1}",
        f"--max-worker-port={w0 + 200}",
        "--num-cpus=2",
        "--object-store-memory=300000000",
        "--disable-usage-stats",
        f"--temp-dir={temp}",
    ]
    started = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    if started.returncode != 0:
        kill_processes_mentioning(str(temp))  # only this head's processes
        pytest.fail(f"ray start --head failed ({started.returncode}):\n{started.stderr[-3000:]}")
    address = f"http://127.0.0.1:{dash}"
    try:
        yield address, env, home
    finally:
        kill_processes_mentioning(str(temp))  # only this head's processes
        shutil.rmtree(temp, ignore_errors=True)


def test_submit_command_forwards_to_ray_job_submit():
    cmd = submit_command("generate", ["--preset", "tiny", "--out", "x"], "http://h:8265", True)
    i = cmd.index("--")
    assert cmd[1:3] == ["job", "submit"] and "--working-dir" in cmd
    assert cmd[i + 1 :] == ["python", "jobs/generate.py", "--preset", "tiny", "--out", "x"]
    with pytest.raises(UsageError, match="no job 'nope'"):
        submit_command("nope", [], None, True)


def test_qgmg_submit_without_a_token_says_how_to_give_one(tmp_path, monkeypatch, capsys):
    from qgmg.cli import main

    for var in [v for v in os.environ if v.startswith("RAY_")]:
        monkeypatch.delenv(var)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.ray/auth_token either
    assert main(["submit", "--address", "http://127.0.0.1:1", "generate", "--out", "x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("qgmg submit: error: no Ray auth token") and "RAY_AUTH_TOKEN_PATH" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_ray_job_submit_runs_a_tiny_generation_to_succeeded(head, tmp_path):
    from qgmg.store import Run

    address, env, home = head
    out = tmp_path / "run"
    job_args = ["--preset", "tiny", "--out", str(out), "--set", "queries.n_train_trajectories=2"]
    job_args += ["--set", "interactions.n_interactions=40"]
    cmd = submit_command("sample_queries", job_args, address, wait=True)
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    assert "SUCCEEDED" in log or "succeeded" in log, log[-3000:]
    run = Run.open(str(out))
    table = run.read_table("queries")
    assert table.num_rows > 0
    assert len(set(table.column("query_id").to_pylist())) == table.num_rows
    assert json.loads((out / "stages" / "queries.json").read_text())["summary"]["queries"] > 0
    assert sorted(str(p.relative_to(home)) for p in home.rglob("*")) == []
