"""`ray job submit` against a head node this test starts on 127.0.0.1 (and stops again)."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from qgmg.commands import submit_command

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def _kill_cluster(temp_dir: Path) -> None:
    """Stop only the Ray processes of this test's head (``ray stop`` would stop every Ray here)."""
    me = str(temp_dir)
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if me in cmd:
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """A Ray head with a dashboard (job server) on 127.0.0.1, on free ports, with 2 CPUs."""
    temp = Path("/tmp") / f"qgmg-raytest-{os.getpid()}"  # short: Ray's socket paths are limited
    gcs, dash, client, mgr, obj, agent = named = _free_ports(6)
    # Ray's worker ports are a window of 200: it must hold none of the named ports above.
    w0 = next(
        w for w in _free_ports(20) if w + 200 <= 65535 and not any(w < p <= w + 200 for p in named)
    )
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    env.pop("RAY_ADDRESS", None)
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
        _kill_cluster(temp)
        pytest.fail(f"ray start --head failed ({started.returncode}):\n{started.stderr[-3000:]}")
    address = f"http://127.0.0.1:{dash}"
    try:
        yield address, env
    finally:
        _kill_cluster(temp)
        shutil.rmtree(temp, ignore_errors=True)


def test_submit_command_forwards_to_ray_job_submit():
    cmd = submit_command("generate", ["--preset", "tiny", "--out", "x"], "http://h:8265", True)
    i = cmd.index("--")
    assert cmd[1:3] == ["job", "submit"] and "--working-dir" in cmd
    assert cmd[i + 1 :] == ["python", "jobs/generate.py", "--preset", "tiny", "--out", "x"]
    with pytest.raises(ValueError, match="no job 'nope'"):
        submit_command("nope", [], None, True)


@pytest.mark.slow
def test_ray_job_submit_runs_a_tiny_generation_to_succeeded(head, tmp_path):
    from qgmg.store import Run

    address, env = head
    out = tmp_path / "run"
    job_args = ["--preset", "tiny", "--out", str(out), "--set", "queries.n_trajectories=2"]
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
