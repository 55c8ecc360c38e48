"""Simulator throughput: ``python -m benchmarks.sim [--json]``.

For B in {1, 16, 64} and Taichi threads in {1, 2}, each in a fresh subprocess (Taichi's thread cap
is fixed per process), on the paper preset's tree: milliseconds per control step, particle-substeps
per second, and the ratio to the same step in vectorised numpy measured in the same process.
Prints one JSON object per line with ``--json``, else a table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

BATCHES = (1, 16, 64)
THREADS = (1, 2)


def _actions(rng: np.random.Generator, b: int, max_action: float) -> np.ndarray:
    return rng.uniform(-max_action, max_action, size=(b, 3)).astype(np.float32)


def _thread_cpu() -> dict[str, float]:
    """CPU seconds of each thread of this process (Linux /proc; empty elsewhere)."""
    import os

    out: dict[str, float] = {}
    try:
        tick = os.sysconf("SC_CLK_TCK")
        for tid in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{tid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            out[tid] = (int(fields[11]) + int(fields[12])) / tick
    except OSError:
        pass
    return out


def _time_steps(world, rng, n: int, max_action: float) -> tuple[float, float]:
    """Best-of-rounds (wall, process CPU) seconds per step. Other processes share the CPU: the
    minimum is the least disturbed figure, and CPU time shows what the threads did."""
    best, cpu = float("inf"), float("inf")
    for _ in range(max(1, n // 3)):
        acts = [_actions(rng, world.batch, max_action) for _ in range(3)]
        t, c = time.perf_counter(), time.process_time()
        for a in acts:
            world.step(a)
        wall = (time.perf_counter() - t) / len(acts)
        if wall < best:
            best, cpu = wall, (time.process_time() - c) / len(acts)
    return best, cpu


def measure(batch: int, threads: int, steps: int, numpy_steps: int, preset: str) -> dict:
    """One configuration, in this process (Taichi is initialised here with ``threads``)."""
    from qgmg import config as C
    from qgmg.sim.numpy_ref import NumpyWorld
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World, approach

    cfg = C.preset(preset)
    init_taichi("cpu", threads)
    tree = make_tree(cfg.tree)
    rng = np.random.default_rng(0)
    # capsules start beside random particles, so contact is part of the measured work
    picks = rng.choice(np.flatnonzero(~tree.pinned), size=batch)
    starts = np.stack([approach(tree, cfg.sim, int(p))[0] for p in picks])
    world = World(tree, cfg.sim, batch)
    world.reset(starts)
    world.step(np.zeros((batch, 3), np.float32))  # compile
    before = _thread_cpu()
    sec, cpu = _time_steps(world, rng, steps, cfg.sim.max_action)
    after = _thread_cpu()
    # how the stepping CPU time split over threads: shows the envs really spread out, even when
    # other processes leave too little CPU for the wall time to show it
    split = sorted((after[t] - before.get(t, 0.0) for t in after), reverse=True)[:threads]
    ref = NumpyWorld(tree, cfg.sim, batch)
    ref.reset(starts)
    t = time.perf_counter()
    for _ in range(numpy_steps):
        ref.step(_actions(rng, batch, cfg.sim.max_action))
    sec_np = (time.perf_counter() - t) / numpy_steps
    work = batch * tree.n_particles * cfg.sim.substeps
    return {
        "bench": "sim",
        "B": batch,
        "threads": threads,
        "ms_per_step": round(1e3 * sec, 3),
        "particle_substeps_per_s": round(work / sec),
        "numpy_ratio": round(sec_np / sec, 1),
        "numpy_ms_per_step": round(1e3 * sec_np, 1),
        "cpu_ms_per_step": round(1e3 * cpu, 3),  # process CPU time: all threads together
        "particle_substeps_per_cpu_s": round(work / cpu),
        "thread_cpu_s": [round(x, 2) for x in split],
        "particles": tree.n_particles,
        "substeps": cfg.sim.substeps,
        "solver_iterations": cfg.sim.solver_iterations,
    }


def main(argv: list[str] | None = None) -> int:
    """Run every (B, threads) pair in a fresh subprocess and print the figures."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sim", description=__doc__)
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument("--steps", type=int, default=30, help="timed Taichi steps per config")
    ap.add_argument("--numpy-steps", type=int, default=2, help="timed numpy steps per config")
    ap.add_argument("--preset", default="paper", help="config preset of the tree and physics")
    ap.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    ap.add_argument("--threads", type=int, nargs="+", default=list(THREADS))
    ap.add_argument("--worker", type=int, nargs=2, metavar=("B", "THREADS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        b, t = args.worker
        print(json.dumps(measure(b, t, args.steps, args.numpy_steps, args.preset)))
        return 0
    if not args.json:
        print(f"{'B':>4} {'thr':>4} {'ms/step':>9} {'particle-substeps/s':>20} {'x numpy':>8}")
    for b in args.batches:
        for t in args.threads:
            cmd = [
                sys.executable,
                "-m",
                "benchmarks.sim",
                "--worker",
                str(b),
                str(t),
                "--steps",
                str(args.steps),
                "--numpy-steps",
                str(args.numpy_steps),
                "--preset",
                args.preset,
            ]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            row = json.loads(out.strip().splitlines()[-1])
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                print(
                    f"{b:>4} {t:>4} {row['ms_per_step']:>9.2f} "
                    f"{row['particle_substeps_per_s']:>20.3g} {row['numpy_ratio']:>8.1f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
