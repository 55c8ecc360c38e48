"""The storms' shared pieces: where the repository and its test servers are, the S3 proxy's
timings, a storm's record (``Storm``), and control of the processes a nemesis starts, waits on
and kills (``benchmarks.chaos``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
BUCKET = "qgmg-storm"
# The storm's client gives up on an answer after READ_TIMEOUT_S; the proxy's delayed answers
# come later than that, so each is a timeout and a retry.
READ_TIMEOUT_S, PROXY_DELAY_S = 1.0, 1.5


def tests_path() -> None:
    """Make ``tests/`` importable (its servers, S3 proxy and sample data)."""
    if str(TESTS) not in sys.path:
        sys.path.insert(0, str(TESTS))


@dataclass
class Storm:
    """One storm's outcome: faults by kind (proxy and nemesis), reruns, what the check found."""

    seed: int
    workload: str
    backend: str
    faults: Counter = field(default_factory=Counter)
    reruns: int = 0
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def line(self) -> dict[str, Any]:
        """The storm as its JSON line."""
        return {
            "bench": "chaos_storm",
            "seed": self.seed,
            "workload": self.workload,
            "backend": self.backend,
            "faults": dict(sorted(self.faults.items())),
            "reruns": self.reruns,
            "mismatch": bool(self.problems),
            "problems": self.problems[:5],
            "notes": self.notes,
            "wall_s": round(self.wall_s, 1),
        }


def start_process(cmd: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    """Start ``cmd`` in the repository, its output appended to ``log``."""
    out = open(log, "ab")  # noqa: SIM115 (the child keeps it)
    out.write(f"\n=== {' '.join(cmd)}\n".encode())
    out.flush()
    return subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)


def wait_for(proc: subprocess.Popen, seconds: float) -> bool:
    """Whether ``proc`` ended within ``seconds``."""
    try:
        proc.wait(timeout=seconds)
        return True
    except subprocess.TimeoutExpired:
        return False


def kill_process(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` (its process group where it leads one) if it still runs, and reap it."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL) if _own_group(proc) else proc.kill()
        proc.wait()


def _own_group(proc: subprocess.Popen) -> bool:
    try:
        return os.getpgid(proc.pid) == proc.pid
    except ProcessLookupError:
        return False


def log_tail(log: Path, n: int = 3000) -> str:
    """The last ``n`` characters of ``log`` ("" if it cannot be read)."""
    try:
        return log.read_text(errors="replace")[-n:]
    except OSError:
        return ""
