"""The one Encode-Process-Decode graph network core (plain torch, no graph library).

A flat batch of graphs is given as node features (V, Fn), edge features (E, Fe), and int64
``senders``/``receivers`` (E,) into the node rows; an optional global feature per graph (G, Fg)
reaches nodes and edges through ``node_graph`` (V,). The same core serves the dynamics model
(out_dim = 3 accelerations) and the diffusion generator (out_dim = 1, the timestep embedding as
the global).

Hidden layers run ``plain_linear`` (``nn.Linear`` then ReLU), which trains. A network built for
CPU inference can switch them, once, to ``fused_linear``: oneDNN's linear+bias+ReLU in one call
(``EncodeProcessDecode.use_fused_kernels``; the kernels and their choice are
``qgmg.models.precision``); it has no backward, so only inference copies use it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from qgmg.config import ModelConfig
from qgmg.models.precision import (
    Linear,
    fastest_linear,
    fused_linear,
    fused_linear_available,
    plain_linear,
)


class MLP(nn.Module):
    """``layers`` fully connected layers, ReLU between, optional LayerNorm on the output.

    The input may be a concatenation of parts, some gathered by an index (``[a, b[idx], ...]``).
    The first layer is applied part by part, ``W [a, b[idx]] = W_a a + (W_b b)[idx]``: projecting
    node latents *before* gathering them onto edges costs V instead of E rows of matmul and never
    materialises the concatenation. Gathered parts are summed first and the direct parts
    accumulate into them in place (``addmm_``); the bias sits on the first of them, so in an
    edge MLP it is added on V node rows rather than E edge rows.
    """

    def __init__(
        self,
        part_dims: list[int],
        width: int,
        out_dim: int,
        layers: int,
        layer_norm: bool,
        gathered: list[bool] | None = None,
    ) -> None:
        super().__init__()
        if layers < 1:
            raise ValueError(f"an MLP needs layers >= 1, got {layers}")
        gathered = gathered or [False] * len(part_dims)
        first_out = width if layers > 1 else out_dim
        self.order = sorted(range(len(part_dims)), key=lambda i: not gathered[i])
        self.first = nn.ModuleList(
            [nn.Linear(d, first_out, bias=(i == self.order[0])) for i, d in enumerate(part_dims)]
        )
        dims = [width] * (layers - 1) + [out_dim]
        self.hidden = nn.ModuleList([nn.Linear(dims[i], dims[i + 1]) for i in range(layers - 1)])
        self.norm = nn.LayerNorm(out_dim) if layer_norm else None
        self.linear: Linear = plain_linear  # the hidden layers' kernel

    def forward(
        self,
        *parts: torch.Tensor | tuple[torch.Tensor, torch.Tensor | None],
        bag: GatherPlan | None = None,
    ) -> torch.Tensor:
        """Apply to one tensor, or to (tensor, gather index or None) parts of a concatenation.

        Two or more gathered parts are summed by one ``embedding_bag`` over their stacked
        projections (one pass instead of a gather per part plus adds: ~4x faster on CPU);
        ``bag`` is ``gather_bag`` of their indices, if the caller reuses it across calls.
        """
        parts = [p if isinstance(p, tuple) else (p, None) for p in parts]
        gathered = [i for i in self.order if parts[i][1] is not None]
        y = None
        first = list(self.first)
        if len(gathered) >= 2:
            tables = [first[i](parts[i][0]) for i in gathered]
            if bag is None:
                bag = gather_bag([parts[i][1] for i in gathered], [len(t) for t in tables])
            y = bag.sum(torch.cat(tables))
        elif gathered:
            i = gathered[0]
            y = first[i](parts[i][0]).index_select(0, parts[i][1])
        for i in self.order[len(gathered) :]:
            x, lin = parts[i][0], first[i]
            if y is None:
                y = lin(x)
            else:
                # In-place ops are not autocast-aware: match y's dtype by hand.
                y = y.addmm_(x.to(y.dtype), lin.weight.t().to(y.dtype))
        return self.finish(y)

    def finish(self, y: torch.Tensor) -> torch.Tensor:
        """The rest of the MLP after its first layer's output ``y``: hidden layers, LayerNorm."""
        if self.hidden:
            y = torch.relu_(y)
            # Unpacked, not sliced: a ModuleList slice builds a new ModuleList on every call.
            *body, last = self.hidden
            for lin in body:
                y = self.linear(y, lin, True)
            y = self.linear(y, last, False)
        return self.norm(y) if self.norm is not None else y


class _GatherSum(torch.autograd.Function):
    """``embedding_bag`` sums whose backward is one sparse matmul with the transposed gather.

    embedding_bag's own backward sorts the indices on every call and scatters row by row (~6x
    the time of the forward on CPU); the gather's transpose, a CSR matrix built once per batch
    and shared by every processor step, turns the backward into one ``sparse.mm``.
    """

    @staticmethod
    def forward(ctx, table: torch.Tensor, plan: GatherPlan) -> torch.Tensor:
        ctx.plan = plan
        return F.embedding_bag(plan.flat, table, plan.offsets, mode="sum")

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        # Sums of up to a node's degree of rows: in float32 whatever the activations' dtype
        # (MKL's sparse matmul has no bfloat16 kernel, and the sums keep their precision).
        wide = grad.dtype if grad.dtype in (torch.float32, torch.float64) else torch.float32
        out = torch.sparse.mm(ctx.plan.transpose(wide), grad.to(wide).contiguous())
        return out.to(grad.dtype), None


@dataclass(eq=False)
class GatherPlan:
    """Which table rows each bag sums: one index per stacked table per bag (``gather_bag``)."""

    flat: torch.Tensor  # (bags * parts,) row of the stacked tables, bag by bag
    offsets: torch.Tensor  # (bags,) start of each bag in ``flat``
    rows: int  # rows of the stacked tables
    parts: int  # indices per bag
    _transposed: dict[torch.dtype, torch.Tensor] = field(default_factory=dict)

    def sum(self, table: torch.Tensor) -> torch.Tensor:
        """(bags, F): the sum of each bag's rows of ``table`` (rows, F)."""
        if table.requires_grad and torch.is_grad_enabled():
            return _GatherSum.apply(table, self)
        return F.embedding_bag(self.flat, table, self.offsets, mode="sum")

    def transpose(self, dtype: torch.dtype) -> torch.Tensor:
        """The (rows, bags) CSR matrix with a one where a bag takes a row (built once)."""
        csr = self._transposed.get(dtype)
        if csr is None:
            order = torch.argsort(self.flat, stable=True)
            counts = torch.bincount(self.flat, minlength=self.rows)
            crow = torch.zeros(self.rows + 1, dtype=torch.int64, device=self.flat.device)
            torch.cumsum(counts, 0, out=crow[1:])
            ones = torch.ones(len(order), dtype=dtype, device=order.device)
            with warnings.catch_warnings():  # "CSR support is in beta": a one-time notice
                warnings.simplefilter("ignore", UserWarning)
                csr = torch.sparse_csr_tensor(
                    crow,
                    order // self.parts,
                    ones,
                    (self.rows, len(self.offsets)),
                    check_invariants=False,
                )
            self._transposed[dtype] = csr
        return csr


def gather_bag(indices: list[torch.Tensor], sizes: list[int]) -> GatherPlan:
    """The plan for summing row idx_k[j] of table k for each j (``GatherPlan.sum``).

    The tables are stacked in order (``sizes`` rows each), so table k's rows are offset by the
    sizes before it; bag j holds one index per table.
    """
    n = len(indices)
    starts = [0]
    for size in sizes[:-1]:
        starts.append(starts[-1] + int(size))
    flat = torch.stack([idx + s for idx, s in zip(indices, starts, strict=True)], 1).reshape(-1)
    rows = indices[0].shape[0]
    offsets = torch.arange(0, n * rows, n, device=flat.device, dtype=flat.dtype)
    return GatherPlan(flat, offsets, starts[-1] + int(sizes[-1]), n)


@dataclass
class Wiring:
    """The index tensors of one flat batch that every processor step shares (built once).

    Without globals ``node_graph``, ``edge_graph`` and ``inv_count`` are None and the steps see
    no global parts.
    """

    senders: torch.Tensor  # (E,)
    receivers: torch.Tensor  # (E,)
    bag: GatherPlan  # gather plan of the edge MLP's gathered parts
    node_graph: torch.Tensor | None = None  # (V,) graph of each node
    edge_graph: torch.Tensor | None = None  # (E,) graph of each edge (its receiver's)
    inv_count: torch.Tensor | None = None  # (G, 1) 1 / nodes of each graph (global update)

    def globals_for(self, g: torch.Tensor | None, index: torch.Tensor | None) -> list:
        """The global part of an MLP input, [(g, index)], or none without globals."""
        return [] if g is None else [(g, index)]


class _ProcessorStep(nn.Module):
    """One message-passing step with its own weights; residual edge, node (and global) updates.

    Edges see [e, h_sender, h_receiver, u]; nodes see [h, sum of incoming e, u]; with
    ``global_update`` the global latent u then takes in the mean node latent of its graph, so
    from the next step on information crosses a whole graph at once instead of one hop a step.
    """

    def __init__(self, latent: int, layers: int, with_global: bool, global_update: bool) -> None:
        super().__init__()
        g = [True] if with_global else []
        n = len(g)
        self.edge = MLP([latent] * (3 + n), latent, latent, layers, True, [False, True, True] + g)
        self.node = MLP([latent] * (2 + n), latent, latent, layers, True, [False, False] + g)
        self.glob = MLP([latent, latent], latent, latent, layers, True) if global_update else None

    def forward(
        self, h: torch.Tensor, e: torch.Tensor, g: torch.Tensor | None, w: Wiring
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(node, edge, global) latents after this step."""
        g_edge = w.globals_for(g, w.edge_graph)
        e = e + self.edge((e, None), (h, w.senders), (h, w.receivers), *g_edge, bag=w.bag)
        agg = torch.zeros_like(h).index_add_(0, w.receivers, e)
        h = h + self.node(h, agg, *w.globals_for(g, w.node_graph))
        if self.glob is not None:  # only built with globals
            mean = torch.zeros_like(g).index_add_(0, w.node_graph, h) * w.inv_count
            g = g + self.glob(g, mean)
        return h, e, g


class EncodeProcessDecode(nn.Module):
    """Encode -> ``mp_steps`` processor steps (separate weights) -> per-node decoder."""

    def __init__(
        self,
        node_in: int,
        edge_in: int,
        out_dim: int,
        latent: int,
        mp_steps: int,
        mlp_layers: int,
        global_in: int = 0,
        global_update: bool = False,
    ) -> None:
        super().__init__()
        sizes = (
            ("node_in", node_in, 1),
            ("edge_in", edge_in, 1),
            ("out_dim", out_dim, 1),
            ("latent", latent, 1),
            ("mp_steps", mp_steps, 1),
            ("mlp_layers", mlp_layers, 1),
            ("global_in", global_in, 0),
        )
        for name, v, lo in sizes:
            if int(v) != v or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if global_update and not global_in:
            raise ValueError("global_update needs global inputs: global_in must be >= 1")
        self.dims = {name: v for name, v, _ in sizes}
        self.dims["global_update"] = int(bool(global_update))
        self.node_enc = MLP([node_in], latent, latent, mlp_layers, layer_norm=True)
        self.edge_enc = MLP([edge_in], latent, latent, mlp_layers, layer_norm=True)
        self.global_enc = (
            MLP([global_in], latent, latent, mlp_layers, layer_norm=True) if global_in else None
        )
        # The last step's global update would have no reader: it is left out.
        self.steps = nn.ModuleList(
            [
                _ProcessorStep(
                    latent, mlp_layers, global_in > 0, global_update and i < mp_steps - 1
                )
                for i in range(mp_steps)
            ]
        )
        self.decoder = MLP([latent], latent, out_dim, mlp_layers, layer_norm=False)

    @classmethod
    def from_config(
        cls, cfg: ModelConfig, node_in: int, edge_in: int, out_dim: int, global_in: int = 0
    ) -> EncodeProcessDecode:
        """The core sized by a ``ModelConfig`` (latent width, steps, MLP depth, global update)."""
        return cls(
            node_in,
            edge_in,
            out_dim,
            cfg.latent,
            cfg.mp_steps,
            cfg.mlp_layers,
            global_in,
            global_update=bool(global_in) and cfg.global_update,
        )

    def forward(
        self,
        nodes: torch.Tensor,
        edges: torch.Tensor,
        senders: torch.Tensor,
        receivers: torch.Tensor,
        globals_: torch.Tensor | None = None,
        node_graph: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-node outputs (V, out_dim) of a flat batch of graphs."""
        d = self.dims
        if nodes.ndim != 2 or nodes.shape[1] != d["node_in"]:
            raise ValueError(f"nodes must be (V, {d['node_in']}), got {tuple(nodes.shape)}")
        if edges.ndim != 2 or edges.shape[1] != d["edge_in"]:
            raise ValueError(f"edges must be (E, {d['edge_in']}), got {tuple(edges.shape)}")
        if senders.shape != (edges.shape[0],) or receivers.shape != (edges.shape[0],):
            raise ValueError("senders and receivers must be (E,) like the edge rows")
        v = nodes.shape[0]
        g = None
        if self.global_enc is None:
            w = Wiring(senders, receivers, gather_bag([senders, receivers], [v, v]))
        else:
            if globals_ is None or node_graph is None:
                raise ValueError("this core has global inputs: pass globals_ and node_graph")
            if globals_.ndim != 2 or globals_.shape[1] != d["global_in"]:
                raise ValueError(f"globals_ must be (G, {d['global_in']})")
            g = self.global_enc(globals_)
            edge_graph = node_graph.index_select(0, receivers)
            # The edge MLPs' gather plan is the same for every step: built once.
            bag = gather_bag([senders, receivers, edge_graph], [v, v, len(globals_)])
            w = Wiring(senders, receivers, bag, node_graph, edge_graph)
            if d["global_update"]:
                count = torch.bincount(node_graph, minlength=len(globals_)).clamp_min(1)
                w.inv_count = (1.0 / count.to(g.dtype)).unsqueeze(1)
        h = self.node_enc(nodes)
        e = self.edge_enc(edges)
        for step in self.steps:
            h, e, g = step(h, e, g, w)
        return self.decoder(h)

    def use_fused_kernels(self, on: bool = True, only_where_faster: bool = False) -> bool:
        """Choose the hidden layers' kernel once: oneDNN's fused linear where ``on`` and this
        torch build and CPU have it for the weights' dtype (CPU inference only: no backward),
        and, with ``only_where_faster``, where and when it pays (``fastest_linear``); else the
        plain one. Returns whether the fused kernel is now in use (on some batches or all)."""
        dtype = next(self.parameters()).dtype
        if not on:
            kernel = plain_linear
        elif only_where_faster:
            kernel = fastest_linear(dtype)
        else:
            kernel = fused_linear if fused_linear_available(dtype) else plain_linear
        for m in self.modules():
            if isinstance(m, MLP):
                m.linear = kernel
        return kernel is not plain_linear

    def flops(self, n_nodes: int, n_edges: int, n_graphs: int = 1) -> int:
        """Multiply-add FLOPs (2 per MAC) of the matmuls of one forward, for throughput figures."""
        d = self.dims
        lat, layers = d["latent"], d["mlp_layers"]

        def mlp_macs(rows: int, in_dim: int, out_dim: int) -> int:
            dims = [in_dim] + [lat] * (layers - 1) + [out_dim]
            return rows * sum(dims[i] * dims[i + 1] for i in range(layers))

        macs = mlp_macs(n_nodes, d["node_in"], lat) + mlp_macs(n_edges, d["edge_in"], lat)
        macs += mlp_macs(n_nodes, lat, d["out_dim"])
        with_g = 1 if d["global_in"] else 0
        if with_g:
            macs += mlp_macs(n_graphs, d["global_in"], lat)
        hidden = (layers - 1) * lat * lat
        per_step = n_edges * lat * lat + n_nodes * 2 * lat * lat  # edge first layer: e, h_s, h_r
        per_step += n_edges * hidden
        per_step += 2 * n_nodes * lat * lat + n_nodes * hidden  # node first layer: h, agg
        per_step += with_g * 2 * n_graphs * lat * lat  # global parts of the first layers
        macs += d["mp_steps"] * per_step
        if d["global_update"]:
            macs += (d["mp_steps"] - 1) * mlp_macs(n_graphs, 2 * lat, lat)
        return 2 * macs
