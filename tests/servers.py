"""Servers the tests start on 127.0.0.1 and stop again: an S3-compatible store and Ray clusters.

Nothing here listens beyond this machine or writes into the home directory:

- ``S3Server``: moto's S3 in a child process (``python tests/servers.py s3 PORT_FILE``). Moto
  checks a conditional put's condition and then puts, with no lock between the two, so two racing
  requests could both pass where S3 itself does the check and the put as one step; this server
  answers one request at a time, which makes every request atomic as S3's are. Credentials are
  dummies in the environment, and AWS config files and instance metadata are switched off.
- ``ray_token``: a Ray auth token in a temp folder and the environment that points Ray at it
  (``RAY_AUTH_TOKEN_PATH``): Ray 2.61's ``ray start`` refuses to run without one, and would
  otherwise look in ``~/.ray``.
- ``RayCluster``: a head and further nodes on 127.0.0.1, each started by a process of its own
  with its own CPUs, ports and temp folder, so one node can be killed alone (``kill_node``).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]


def free_ports(n: int) -> list[int]:
    """``n`` distinct ports free on 127.0.0.1 right now."""
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


# --------------------------------------------------------------------------------------------
# S3
# --------------------------------------------------------------------------------------------


class S3Server:
    """Moto's S3 on 127.0.0.1 in a child process: ``start()``, ``env``, ``bucket()``, ``stop()``."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def env(self) -> dict[str, str]:
        """What a client of this server needs in its environment (and nothing of the user's)."""
        return {
            "AWS_ACCESS_KEY_ID": "qgmg-test",
            "AWS_SECRET_ACCESS_KEY": "qgmg-test",
            "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_REGION": "us-east-1",
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_CONFIG_FILE": str(self.folder / "no-aws-config"),
            "AWS_SHARED_CREDENTIALS_FILE": str(self.folder / "no-aws-credentials"),
            "AWS_EC2_METADATA_DISABLED": "true",
        }

    def start(self, timeout_s: float = 60.0) -> S3Server:
        self.folder.mkdir(parents=True, exist_ok=True)
        port_file = self.folder / "port"
        port_file.unlink(missing_ok=True)  # a previous server's
        log = open(self.folder / "s3.log", "wb")  # noqa: SIM115 (the child keeps it)
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "s3", str(port_file)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env={k: v for k, v in os.environ.items() if not k.startswith("AWS_")},
        )
        deadline = time.monotonic() + timeout_s
        while not port_file.exists() or not port_file.read_text().strip():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                text = (self.folder / "s3.log").read_text(errors="replace")[-3000:]
                raise RuntimeError(f"the S3 test server did not start:\n{text}")
            time.sleep(0.05)
        self.port = int(port_file.read_text())
        return self

    def client(self):
        import botocore.session

        session = botocore.session.get_session()
        return session.create_client(
            "s3",
            endpoint_url=self.endpoint,
            region_name="us-east-1",
            aws_access_key_id="qgmg-test",
            aws_secret_access_key="qgmg-test",
        )

    def bucket(self, name: str) -> str:
        """Create bucket ``name``; returns it."""
        self.client().create_bucket(Bucket=name)
        return name

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


def _serve_s3(port_file: str) -> None:
    """Moto's S3 app behind a lock (one request at a time), on a free port of 127.0.0.1."""
    import logging

    from moto.moto_server.werkzeug_app import (
        DomainDispatcherApplication,
        MotoRequestHandler,
        create_backend_app,
    )
    from werkzeug.serving import make_server

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    app = DomainDispatcherApplication(create_backend_app)
    lock = threading.Lock()

    def one_at_a_time(environ, start_response):
        with lock:  # the whole request, body included, is one step
            return [b"".join(app(environ, start_response))]

    server = make_server(
        "127.0.0.1", 0, one_at_a_time, threaded=True, request_handler=MotoRequestHandler
    )
    tmp = port_file + ".tmp"
    Path(tmp).write_text(str(server.server_address[1]))
    os.replace(tmp, port_file)
    signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=server.shutdown).start())
    server.serve_forever()


# --------------------------------------------------------------------------------------------
# Ray
# --------------------------------------------------------------------------------------------


def ray_token(folder: Path) -> dict[str, str]:
    """Write a fresh Ray auth token under ``folder``; the environment that points Ray at it."""
    path = Path(folder) / "ray_auth_token"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(secrets.token_hex(32))  # the form `ray get-auth-token --generate` writes
    path.chmod(0o600)
    return {"RAY_AUTH_TOKEN_PATH": str(path)}


def kill_processes_mentioning(text: str) -> int:
    """SIGKILL every process whose command line contains ``text`` as a whole path or word, not
    as the start of a longer one (pid 123's folder is not pid 1234's, node n1 is not node n10);
    how many were killed."""
    mention = re.compile(re.escape(text) + r"(?![0-9A-Za-z_.-])")
    killed = 0
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if mention.search(cmd):
            try:
                os.kill(int(pid), signal.SIGKILL)
                killed += 1
            except ProcessLookupError:
                pass
    return killed


class RayCluster:
    """A Ray head and more nodes on 127.0.0.1, each started on its own."""

    def __init__(self, name: str, env: dict[str, str]):
        # Short: Ray's socket paths must stay under the kernel's 108 characters.
        self.base = Path("/tmp") / f"qgmg-{name}-{os.getpid()}"
        self.env = {**os.environ, **env, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
        self.env.pop("RAY_ADDRESS", None)
        # Ray replaces 127.0.0.1 by this machine's outward address wherever it meets it, unless
        # told it is not in a cluster; then every process of it (and the driver) stays on
        # loopback. `ray start` refuses to add nodes in that mode, so nodes start through
        # Ray's Node class (as `ray start` itself and ray.cluster_utils do).
        self.env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        self.env["RAY_USAGE_STATS_ENABLED"] = "0"
        self.nodes: list[Path] = []
        self.address: str | None = None
        self._used: list[int] = []

    def _ports(self, n: int) -> list[int]:
        ports = [p for p in free_ports(n + 8) if p not in self._used][:n]
        self._used += ports
        return ports

    def _window(self, size: int = 60) -> int:
        """The first port of a window of ``size`` free-looking ports holding no named port."""
        for w in free_ports(30):
            if w + size <= 65535 and not any(w <= p <= w + size for p in self._used):
                self._used += list(range(w, w + size + 1))
                return w
        raise RuntimeError("no free window of worker ports")

    def add_node(self, num_cpus: int, *, head: bool = False) -> Path:
        """Start a node with ``num_cpus`` CPUs (the first one the head); its temp folder."""
        temp = self.base / f"n{len(self.nodes)}"
        mgr, obj, agent, grpc, metrics, renv = self._ports(6)
        w0 = self._window()
        params = {
            "node_manager_port": mgr,
            "object_manager_port": obj,
            "dashboard_agent_listen_port": agent,
            "metrics_agent_port": grpc,
            "metrics_export_port": metrics,
            "runtime_env_agent_port": renv,
            "min_worker_port": w0 + 1,
            "max_worker_port": w0 + 60,
            "num_cpus": num_cpus,
            "num_gpus": 0,
            "object_store_memory": 200_000_000,
            "temp_dir": str(temp),
            "include_dashboard": False,
        }
        if head:
            (gcs, client) = self._ports(2)
            params.update(gcs_server_port=gcs, ray_client_server_port=client)
            # A lost node is declared dead within seconds, not the default half minute.
            params["_system_config"] = {
                "health_check_period_ms": 1000,
                "health_check_timeout_ms": 1000,
                "health_check_failure_threshold": 3,
            }
            self.address = f"127.0.0.1:{gcs}"
        else:
            params["gcs_address"] = self.address
        cmd = [sys.executable, str(Path(__file__).resolve()), "ray-node", json.dumps(params)]
        started = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=180)
        self.nodes.append(temp)
        if started.returncode != 0:
            self.stop()
            raise RuntimeError(
                f"a Ray node did not start ({started.returncode}):\n{started.stderr[-3000:]}"
            )
        return temp

    def kill_node(self, temp: Path) -> int:
        """SIGKILL every process of one node (raylet, agents, workers): a machine lost."""
        return kill_processes_mentioning(str(temp))

    def stop(self) -> None:
        """Kill this cluster's processes only (``ray stop`` would stop every Ray here)."""
        for temp in reversed(self.nodes):
            self.kill_node(temp)
        shutil.rmtree(self.base, ignore_errors=True)


def _start_ray_node(params_json: str) -> None:
    """Start one Ray node on 127.0.0.1 whose processes outlive this one (as `ray start` does)."""
    import ray._private.node
    from ray._private.parameter import RayParams

    params = json.loads(params_json)
    head = "gcs_address" not in params
    ray_params = RayParams(node_ip_address="127.0.0.1", **params)
    ray._private.node.Node(ray_params, head=head, shutdown_at_exit=False, spawn_reaper=False)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "s3":
        _serve_s3(sys.argv[2])
    elif len(sys.argv) == 3 and sys.argv[1] == "ray-node":
        _start_ray_node(sys.argv[2])
    else:
        sys.exit("usage: python tests/servers.py s3 PORT_FILE | ray-node PARAMS_JSON")
