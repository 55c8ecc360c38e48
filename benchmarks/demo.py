"""The main job on the local preset, timed, with peak memory over all its processes.

    python -m benchmarks.demo --json [--out DIR] [--preset local]

Runs ``jobs/pipeline.py`` in a subprocess (so its local Ray is its own), samples the resident
memory of that process tree once a second, and prints the report's headline figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# A generator method's figures, as qgmg.evaluate.versus gives them.
HEADLINE_KEYS = ("speedup", "cost_gap", "gap_ci_high", "generator_minus_contact")


def _tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and all its descendants (read from /proc: Linux)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    page = os.sysconf("SC_PAGE_SIZE")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            statm = Path(f"/proc/{entry}/statm").read_text().split()
        except OSError:  # the process ended while we looked
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry))
        rss[int(entry)] = int(statm[1]) * page
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo.extend(children.get(p, []))
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--preset", default="local")
    ap.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    args = ap.parse_args()
    tmp = None if args.out else tempfile.TemporaryDirectory()
    out = args.out or str(Path(tmp.name) / "demo")
    script = str(ROOT / "jobs" / "pipeline.py")
    cmd = [sys.executable, script, "--preset", args.preset, "--out", out]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    peak = [0]

    def watch() -> None:
        while proc.poll() is None:
            peak[0] = max(peak[0], _tree_rss(proc.pid))
            time.sleep(1.0)

    threading.Thread(target=watch, daemon=True).start()
    rc = proc.wait()
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"pipeline failed with exit code {rc}")
    stages = Path(out) / "stages"
    report = json.loads((stages / "report.json").read_text())["summary"]
    labels = json.loads((stages / "stage2.json").read_text())["summary"]
    last = json.loads((stages / "last-all.json").read_text())
    hybrid = report.get("hybrid") or {}
    line = {
        "bench": "demo",
        "preset": args.preset,
        "wall_s": round(wall, 1),
        "peak_rss_gib": round(peak[0] / 2**30, 2),
        "n_train_labels": labels.get("labels"),
        "n_infeasible": labels.get("infeasible"),
        "n_test": report.get("n_cost"),
        "n_alone": report.get("n_alone"),
        # The paper's generator (its sample alone); the hybrid generator+contact beside it.
        **{k: report.get(k) for k in HEADLINE_KEYS},
        "hybrid": {k: hybrid.get(k) for k in HEADLINE_KEYS},
        "minimal_over_full_cost": report.get("minimal_over_full_cost"),
        "resolution_matters": report.get("resolution_matters"),
        "stages_s": last["stages_s"],
    }
    print(json.dumps(line) if args.json else line)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
