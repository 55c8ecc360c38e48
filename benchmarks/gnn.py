"""GNN dynamics throughput: 64 graphs per forward, presets local and paper (issue 3).

``python -m benchmarks.gnn --json`` prints one JSON line per (preset, ω, dtype, threads):
ms_per_forward (the network over 64 graphs, in the chunks GNNDynamics uses), gflops_per_s of its
matmuls, matmul_gflops_per_s (a dense square matmul of the same dtype, same threads, same run) and
ms_per_step (a whole GNNDynamics rollout step: contacts, features, forward, integration), then one
``gnn_ratio`` line per preset (full over minimal forward time at the preset's inference dtype).
Models are untrained (timing does not depend on the weights); graphs are built from the tree's
rest pose with the capsule touching a branch, so contact edges are present.

``--flops`` times instead, on the same full-resolution graphs, the network with every MLP's first
layer split by parts (``W_e e + W_s h_s + W_r h_r``: node products once per vertex, gathered per
edge; what the model runs) against that layer as one matmul over the gathered concatenation
[e, h_s, h_r] (the unsplit layer, same weights), checks that the two agree, and prints a
``gnn_flops`` line per (preset, threads).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import numpy as np
import torch

from qgmg import config
from qgmg.graph import make_graph, make_resolution
from qgmg.models.dynamics import DynamicsModel
from qgmg.models.gnn import MLP
from qgmg.models.gnn_dynamics import GNNDynamics
from qgmg.sim.state import State
from qgmg.sim.tree import make_tree

GRAPHS = 64
MATMUL_N = 1024


def _best(fn, repeats: int, min_time: float) -> float:
    """Smallest wall time of ``fn`` over ``repeats`` calls (and at least ``min_time`` seconds)."""
    fn()
    best, spent, n = float("inf"), 0.0, 0
    while n < repeats or spent < min_time:
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        best, spent, n = min(best, dt), spent + dt, n + 1
    return best


def _omegas(k: int) -> dict[str, np.ndarray]:
    half = np.zeros(k, np.int8)
    half[::2] = 1
    return {"full": np.ones(k, np.int8), "half": half, "minimal": np.zeros(k, np.int8)}


def _rest_state(tree, sim) -> State:
    """The tree at rest, the capsule's surface touching a particle at 70% of the tree's height."""
    p, h = tree.n_particles, sim.velocity_history
    free = np.flatnonzero(~tree.pinned)
    target = free[np.argsort(tree.rest[free, 2])[int(0.7 * len(free))]]
    ee = tree.rest[target] + np.array([0.0, -sim.capsule_radius, 0.0], np.float32)
    rng = np.random.default_rng(0)
    return State(
        pos=tree.rest[None],
        vel=np.zeros((1, p, 3)),
        ee_pos=ee[None],
        ee_hist=rng.normal(0, 0.01, (1, h, 3)),
        vel_hist=rng.normal(0, 0.01, (1, p, h, 3)),
    )


def bench_graphs(dyn: GNNDynamics, omega: np.ndarray, state: State, max_action: float) -> list:
    """``GRAPHS`` graphs of ``state`` at ``omega``, in the chunks ``dyn`` runs them, the capsule
    moving at half the action bound."""
    chunk = min(dyn.chunk_for(dyn.resolution.n_vertices(omega)), GRAPHS)
    graphs = []
    for c0 in range(0, GRAPHS, chunk):
        n = min(chunk, GRAPHS - c0)
        batch = dyn.builder.repeated(omega, n)
        pos, vel = dyn.builder.state_rows(batch, state)
        act = torch.full((n, 3), 0.5 * max_action)
        graphs.append(make_graph(batch, pos, vel, act, *dyn.geometry))
    return graphs


def _untrained(name: str, overrides: list[str] | None) -> tuple:
    """(config, tree, resolution, untrained model in eval mode, rest state) of a preset."""
    cfg = config.preset(name, overrides or None)
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    torch.manual_seed(0)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history).eval()
    return cfg, tree, res, model, _rest_state(tree, cfg.sim)


def bench_preset(
    name: str, threads: list[int], repeats: int, min_time: float, overrides: list[str] | None = None
) -> list[dict]:
    """Rows for one preset (with optional ``section.key=value`` overrides)."""
    cfg, tree, res, model, state = _untrained(name, overrides)
    rows = []
    for dtype_name in ("fp32", "bf16"):
        dtype = torch.float32 if dtype_name == "fp32" else torch.bfloat16
        dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=dtype_name == "bf16")
        net = dyn.model  # the model as GNNDynamics runs it (bf16 network for bf16)
        a = torch.randn(MATMUL_N, MATMUL_N, dtype=dtype)
        b = torch.randn(MATMUL_N, MATMUL_N, dtype=dtype)
        for om_name, om in _omegas(tree.n_segments).items():
            v = res.n_vertices(om)
            graphs = bench_graphs(dyn, om, state, cfg.sim.max_action)
            chunk = graphs[0].batch.n_graphs
            n_nodes = sum(g.nodes.shape[0] for g in graphs)
            n_edges = sum(g.edges.shape[0] for g in graphs)
            flops = sum(
                model.net.flops(g.nodes.shape[0], g.edges.shape[0], g.batch.n_graphs)
                for g in graphs
            )
            actions = torch.zeros(GRAPHS, 4, 3)

            def forward(graphs=graphs, net=net):
                for g in graphs:
                    net.net_output(g)

            def matmul(a=a, b=b):
                return a @ b

            def rollout(d=dyn, o=om, acts=actions):
                d.rollout(state, o, acts)

            for th in threads:
                torch.set_num_threads(th)
                with torch.inference_mode():
                    # the dense matmul before and after: the best of both, in the same conditions
                    t_mm = _best(matmul, repeats, min_time / 4)
                    t_fw = _best(forward, repeats, min_time)
                    t_mm = min(t_mm, _best(matmul, repeats, min_time / 4))
                t_step = _best(rollout, 1, 0.0) / actions.shape[1]
                rows.append(
                    {
                        "bench": "gnn",
                        "preset": name,
                        "omega": om_name,
                        "dtype": dtype_name,
                        "threads": th,
                        "vertices": v,
                        "graph_nodes": n_nodes,
                        "graph_edges": n_edges,
                        "chunk_graphs": chunk,
                        "ms_per_forward": round(t_fw * 1e3, 3),
                        "gflops_per_s": round(flops / t_fw / 1e9, 1),
                        "matmul_gflops_per_s": round(2 * MATMUL_N**3 / t_mm / 1e9, 1),
                        "ms_per_step": round(t_step * 1e3, 3),
                    }
                )
    return rows


def concat_forward(self: MLP, *parts, bag=None) -> torch.Tensor:
    """``MLP.forward`` with the first layer unsplit: gather every part onto the rows, concatenate,
    one matmul with the parts' weights side by side (``unsplit_first_layers`` joins them once)."""
    del bag
    parts = [p if isinstance(p, tuple) else (p, None) for p in parts]
    x = torch.cat([t if idx is None else t.index_select(0, idx) for t, idx in parts], 1)
    weight, bias = self.unsplit
    return self.finish(torch.nn.functional.linear(x, weight, bias))


@contextlib.contextmanager
def unsplit_first_layers(net: torch.nn.Module):
    """Every MLP of ``net`` runs ``concat_forward`` inside the block, its first layer's weights
    joined into one matrix before the block, as an unsplit layer holds them."""
    mlps = [m for m in net.modules() if isinstance(m, MLP)]
    for m in mlps:
        m.unsplit = (
            torch.cat([lin.weight for lin in m.first], 1),
            next(lin.bias for lin in m.first if lin.bias is not None),
        )
    split = MLP.forward
    MLP.forward = concat_forward
    try:
        yield
    finally:
        MLP.forward = split
        for m in mlps:
            del m.unsplit


def flops_rows(
    name: str, threads: list[int], repeats: int, min_time: float, overrides: list[str] | None
) -> list[dict]:
    """``gnn_flops`` rows: split against unsplit first layers on the preset's full graphs."""
    cfg, tree, res, model, state = _untrained(name, overrides)
    dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False)
    graphs = bench_graphs(dyn, np.ones(tree.n_segments, np.int8), state, cfg.sim.max_action)
    n_nodes = sum(g.nodes.shape[0] for g in graphs)
    n_edges = sum(g.edges.shape[0] for g in graphs)

    def forward():
        return [dyn.model.net_output(g) for g in graphs]

    rows = []
    with torch.inference_mode():
        new = torch.cat(forward())
        with unsplit_first_layers(dyn.model):
            old = torch.cat(forward())
        err = float((new - old).abs().max() / old.abs().max().clamp_min(1e-30))
        for th in threads:
            torch.set_num_threads(th)
            t_new = _best(forward, repeats, min_time)
            with unsplit_first_layers(dyn.model):
                t_old = _best(forward, repeats, min_time)
            t_new = min(t_new, _best(forward, repeats, min_time))  # both sides of the old one
            rows.append(
                {
                    "bench": "gnn_flops",
                    "preset": name,
                    "dtype": "fp32",
                    "threads": th,
                    "graph_nodes": n_nodes,
                    "graph_edges": n_edges,
                    "us_per_vertex_old": round(t_old * 1e6 / n_nodes, 4),
                    "us_per_vertex_new": round(t_new * 1e6 / n_nodes, 4),
                    "ratio": round(t_old / t_new, 2),
                    "max_rel_diff": float(f"{err:.2e}"),
                }
            )
    return rows


def ratio_rows(rows: list[dict]) -> list[dict]:
    """Full over minimal forward time per preset at its inference dtype, each at its best thread
    count (on a shared machine one of the counts can be starved; the best is what a run gets)."""
    out = []
    for name in dict.fromkeys(r["preset"] for r in rows):
        dtype = "bf16" if config.preset(name).model.bf16 else "fp32"
        best: dict[str, float] = {}
        for r in rows:
            if r["preset"] == name and r["dtype"] == dtype:
                best[r["omega"]] = min(best.get(r["omega"], float("inf")), r["ms_per_forward"])
        out.append(
            {
                "bench": "gnn_ratio",
                "preset": name,
                "dtype": dtype,
                "full_over_minimal": round(best["full"] / best["minimal"], 2),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its lines."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default: a table)")
    ap.add_argument("--presets", default="local,paper", help="comma-separated presets")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per figure (min taken)")
    ap.add_argument("--min-time", type=float, default=0.5, help="seconds per figure at least")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--flops", action="store_true", help="split against unsplit first layers")
    args = ap.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    rows = []
    for name in args.presets.split(","):
        if args.flops:
            rows += flops_rows(name, threads, args.repeats, args.min_time, args.overrides)
        else:
            rows += bench_preset(name, threads, args.repeats, args.min_time, args.overrides)
    if not args.flops:
        rows += ratio_rows(rows)
    for r in rows:
        if args.json:
            print(json.dumps(r))
        else:
            print("  ".join(f"{k}={v}" for k, v in r.items() if k != "bench"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
