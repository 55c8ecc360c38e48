"""Simulator figures: ``python -m benchmarks.sim [--json] [--parts ...]``.

``throughput``: for B in {1, 16, 64} and Taichi threads in {1, 2}, each in a fresh subprocess
(Taichi's thread cap is fixed per process), on the paper preset's tree: milliseconds per control
step, particle-substeps per second (also per CPU second: other processes share the machine), and
the ratio to the same step in vectorised numpy; plus ms per control step at B=1 on `local`.

``material``: the release experiment (``qgmg.sim.modes.release``: the top of the trunk pushed
9 cm, held, let go; damped sine fitted to its trace) for the same tree seed at substeps
{25, 50, 100} x iterations {4, 8} in `local` and `paper`, the spread (max - min) / mean of those
frequencies within and across presets, and the rods' natural frequencies (modal analysis).

``radius``: the tip stiffness of two straight rods whose radii differ 2x (a beam: 16x).

``drop``: the share of the interaction and query samplers' pushes flagged unstable, by reason.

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
    from qgmg import config
    from qgmg.sim.numpy_ref import NumpyWorld
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World, approach

    cfg = config.preset(preset)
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


PARTS = ("throughput", "material", "radius", "drop")


def _trunk_top(tree) -> int:
    trunk = np.flatnonzero(tree.branch == 0)
    return int(trunk[np.argmax(tree.rest[trunk, 2])])


def _material_row(preset: str, seed: int, excite: str, substeps: int, iters: int, r) -> dict:
    """One ``sim_material`` line from a release ``r``."""
    return {
        "bench": "sim_material",
        "preset": preset,
        "seed": seed,
        "excite": excite,
        "substeps": substeps,
        "iterations": iters,
        "freq_hz": round(r.fit.freq_hz, 4),
        "damping_ratio": round(r.fit.damping_ratio, 4),
        "residual_mm": round(1e3 * r.residual, 3),
        "pushed_mm": round(1e3 * r.pushed, 1),
        "fit_rms_mm": round(1e3 * r.fit.rms, 2),
        "unstable": r.unstable,
    }


def material(presets=("local", "paper"), substeps=(25, 50, 100), iterations=(4, 8), seed=0):
    """sim_material rows (one release each), sim_invariance rows and sim_modal rows."""
    from qgmg import config
    from qgmg.sim.modes import natural_frequencies, release
    from qgmg.sim.tree import make_tree

    rows, freqs = [], {}
    for preset in presets:
        base = config.preset(preset, {"tree.seed": seed})
        tree = make_tree(base.tree)
        modal = natural_frequencies(tree, base.sim, 3)
        rows.append(
            {
                "bench": "sim_modal",
                "preset": preset,
                "seed": seed,
                "natural_hz": [round(float(f), 4) for f in modal],
            }
        )
        for sub in substeps:
            for it in iterations:
                cfg = config.override(base, {"sim.substeps": sub, "sim.solver_iterations": it})
                t = time.perf_counter()
                r = release(tree, cfg.sim, particle=_trunk_top(tree))
                freqs.setdefault(preset, []).append(r.fit.freq_hz)
                row = _material_row(preset, seed, "trunk_top", sub, it, r)
                rows.append({**row, "wall_s": round(time.perf_counter() - t, 2)})

        # the first protocol, at the preset's own setting: a main branch's tip carries
        # its own modes besides the tree's sway, so one damped sine describes it less well
        r = release(tree, base.sim)
        rows.append(
            _material_row(
                preset, seed, "main_branch_tip", base.sim.substeps, base.sim.solver_iterations, r
            )
        )

    def spread(f):
        f = np.asarray(f)
        return round(float((f.max() - f.min()) / f.mean()), 4)

    for preset, f in freqs.items():
        rows.append({"bench": "sim_invariance", "scope": preset, "freq_spread": spread(f)})
    if len(freqs) > 1:
        everything = [x for f in freqs.values() for x in f]
        scope = "+".join(freqs)
        rows.append({"bench": "sim_invariance", "scope": scope, "freq_spread": spread(everything)})
    return rows


def radius(length=0.8, r_thin=0.01, spacing=0.02):
    """The sim_radius row: tip stiffness of rods of radius r and 2r (gravity off: the elastic
    stiffness alone), against Euler-Bernoulli 3 E I / L^3."""
    from qgmg import config
    from qgmg.sim.modes import tip_stiffness
    from qgmg.sim.tree import make_rod

    cfg = config.preset("local", {"sim.gravity": 0.0})
    ks, beam = [], []
    for r in (r_thin, 2 * r_thin):
        rod = make_rod(cfg.tree, length, r, spacing)
        ks.append(tip_stiffness(rod, cfg.sim))
        z = rod.slice_center[:, 2]  # elastic from the last pinned slice's centre up
        free_len = float(z.max() - z[int(np.unique(rod.slice_of[rod.pinned]).max())])
        beam.append(3 * cfg.sim.youngs_modulus * np.pi * r**4 / 4 / free_len**3)
    return {
        "bench": "sim_radius",
        "radii_m": [r_thin, 2 * r_thin],
        "tip_stiffness_n_per_m": [round(k, 3) for k in ks],
        "beam_3EI_L3": [round(float(b), 3) for b in beam],
        "stiffness_ratio": round(ks[1] / ks[0], 3),
        "goal": 16.0,
    }


def drop(preset="local", interactions=300, queries=250, batch=16, seed=0):
    """The sim_drop row: pushes of the interaction and query samplers flagged unstable."""
    from qgmg import config
    from qgmg.graph import make_resolution
    from qgmg.interactions import collect_interactions
    from qgmg.queries import sample_queries
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    cfg = config.preset(preset, {"tree.seed": seed})
    tree = make_tree(cfg.tree)
    world = World(tree, cfg.sim, batch)
    reasons: dict[str, int] = {}
    rng = np.random.default_rng(seed)
    out = collect_interactions(
        world, make_resolution(tree, cfg.graph), cfg, rng, interactions, reasons=reasons
    )
    n_int = interactions - int(out["n_no_start"])
    f_int = int(out["n_unstable"])
    sample = sample_queries(world, cfg, seed, list(range(queries)))
    n_q = sample.n_trajectories - sample.n_no_start
    for name, n in sample.unstable_reasons.items():
        reasons[name] = reasons.get(name, 0) + n
    pushes, flagged = n_int + n_q, f_int + sample.n_unstable
    return {
        "bench": "sim_drop",
        "preset": preset,
        "pushes": pushes,
        "interaction_pushes": n_int,
        "query_pushes": n_q,
        "flagged": flagged,
        "flagged_fraction": round(flagged / max(pushes, 1), 4),
        "by_reason": reasons,
    }


def _step_ms(preset: str, steps: int) -> dict:
    """ms per control step of one B=1 world on one thread (what an MPC episode steps)."""
    from qgmg import config
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World, approach

    cfg = config.preset(preset)
    init_taichi("cpu", 1)
    tree = make_tree(cfg.tree)
    rng = np.random.default_rng(0)
    world = World(tree, cfg.sim, 1)
    world.reset(approach(tree, cfg.sim, _trunk_top(tree))[0][None])
    world.step(np.zeros((1, 3), np.float32))
    sec, cpu = _time_steps(world, rng, steps, cfg.sim.max_action)
    return {
        "bench": "sim_step",
        "preset": preset,
        "B": 1,
        "threads": 1,
        "ms_per_step": round(1e3 * sec, 3),
        "cpu_ms_per_step": round(1e3 * cpu, 3),
        "particles": tree.n_particles,
        "substeps": cfg.sim.substeps,
        "solver_iterations": cfg.sim.solver_iterations,
    }


def _emit(row: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(row), flush=True)
    else:
        print("  ".join(f"{k}={v}" for k, v in row.items()), flush=True)


def main(argv: list[str] | None = None) -> int:
    """Run the chosen parts and print their figures."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sim", description=__doc__)
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    ap.add_argument("--steps", type=int, default=30, help="timed Taichi steps per config")
    ap.add_argument("--numpy-steps", type=int, default=2, help="timed numpy steps per config")
    ap.add_argument("--preset", default="paper", help="config preset of the throughput rows")
    ap.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    ap.add_argument("--threads", type=int, nargs="+", default=list(THREADS))
    ap.add_argument("--worker", type=int, nargs=2, metavar=("B", "THREADS"), help=argparse.SUPPRESS)
    ap.add_argument("--step-worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        b, t = args.worker
        print(json.dumps(measure(b, t, args.steps, args.numpy_steps, args.preset)))
        return 0
    if args.step_worker:
        print(json.dumps(_step_ms(args.step_worker, args.steps)))
        return 0

    def sub(extra: list[str]) -> dict:
        cmd = [sys.executable, "-m", "benchmarks.sim", *extra, "--steps", str(args.steps)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    if "throughput" in args.parts:
        for b in args.batches:
            for t in args.threads:
                extra = ["--worker", str(b), str(t), "--numpy-steps", str(args.numpy_steps)]
                _emit(sub(extra + ["--preset", args.preset]), args.json)
        for preset in ("local", "paper"):
            _emit(sub(["--step-worker", preset]), args.json)
    if {"material", "radius", "drop"} & set(args.parts):
        from qgmg.sim.runtime import init_taichi

        init_taichi("cpu", 1)
    if "material" in args.parts:
        for row in material():
            _emit(row, args.json)
    if "radius" in args.parts:
        _emit(radius(), args.json)
    if "drop" in args.parts:
        _emit(drop(), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
