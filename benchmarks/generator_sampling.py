"""Time ω sampling of the diffusion model generator (the preset's reverse chain) on this machine.

Sampling cost does not depend on the weights, so an untrained generator of the preset's sizes is
timed. Prints seconds per ``sample`` call (graph building included) for one query and n samples,
and for a flat batch of Q queries, at the given torch thread count. The chain is
``generator.sample_steps`` respaced steps of the T trained ones (0: all T), as planning samples.

    python -m benchmarks.generator_sampling [--preset local] [--threads 1] [--json]

``--json`` prints one object per line instead of the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from qgmg import config
from qgmg.models.generator import ModelGenerator
from qgmg.models.query_graph import QueryLayout, QueryScales
from qgmg.sim.tree import make_tree


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    config.add_arguments(ap)
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--samples", default="1,8", help="comma-separated n per query")
    ap.add_argument("--queries", type=int, default=8, help="Q of the flat multi-query batch")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = config.from_arguments(args)
    tree = make_tree(cfg.tree)
    layout = QueryLayout.from_tree(tree, cfg)
    rng = np.random.default_rng(0)
    s1 = tree.rest + rng.normal(0, 0.002, tree.rest.shape).astype(np.float32)
    sg = s1 + rng.normal(0, 0.01, tree.rest.shape).astype(np.float32)
    ee = {"ee1": s1[0] + 0.05, "eeg": sg[0] + 0.05}  # an effector beside the tree
    scales = QueryScales.fit(layout, layout.query_positions(s1, sg, **ee))
    gen = ModelGenerator.create(layout, scales, cfg, device=args.device, seed=0, inference=True)
    g = cfg.generator
    chain = len(gen.chain()[1])
    lines: list[dict] = []
    say = print if not args.json else (lambda *_: None)

    def record(queries: int, n: int, seconds: float) -> float:
        """Keep one figure's line; its milliseconds per call."""
        ms = seconds * 1e3
        lines.append(
            {"bench": "generator_sampling", "preset": cfg.preset, "threads": args.threads}
            | {"device": args.device, "queries": queries, "n": n, "chain_steps": chain}
            | {"ms_per_call": round(ms, 2), "ms_per_step": round(ms / chain, 3)}
        )
        return ms

    say(
        f"preset={cfg.preset} P={tree.n_particles} V={layout.n_vertices} (z_1-G: "
        f"{layout.n_nodes} nodes, {len(layout.edges()[0]) + 4 * layout.effector_k} edges) "
        f"K={layout.n_segments} "
        f"latent={g.latent} mp_steps={g.mp_steps} T={g.diffusion_steps} sampled={chain} "
        f"threads={args.threads} "
        f"device={args.device}"
    )
    gen.sample(s1, sg, 1, seed=0, **ee)  # warm-up (allocator, first-call overheads)
    for n in (int(x) for x in args.samples.split(",")):
        times = [gen.sample(s1, sg, n, seed=r, **ee)[1] for r in range(args.repeats)]
        ms = record(1, n, statistics.median(times))
        say(
            f"  1 query x n={n:<3d}: {ms:8.1f} ms per sample() call "
            f"({ms / chain:.2f} ms per denoising step)"
        )
    q = args.queries
    s1q, sgq = np.repeat(s1[None], q, 0), np.repeat(sg[None], q, 0)
    eeq = {k: np.repeat(v[None], q, 0) for k, v in ee.items()}
    start = time.perf_counter()
    gen.sample_positions(layout.query_positions(s1q, sgq, **eeq), 1, seed=0)
    ms = record(q, 1, time.perf_counter() - start)
    say(f"  {q} queries x n=1 in one flat batch: {ms:8.1f} ms")
    if args.json:
        for line in lines:
            print(json.dumps(line))
    return lines


if __name__ == "__main__":
    main()
