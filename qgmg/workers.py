"""Ray worker actors: each holds a Taichi world, the tree and loaded models, and runs whole units.

One remote call is one unit of work (an interaction shard, a queries shard, one query's stage 1 or
stage 2, one evaluation episode), never a horizon step. Every unit persists its own result through
the store and returns small metadata. Seeds come from the run seed and the item id, so a retried
unit recomputes exactly what the first attempt would have.

The actor is thin: what a stage computes lives in its stage module (``qgmg.interactions``,
``qgmg.queries``, ``qgmg.optimize.stage1`` / ``stage2``), as plain functions taking the world, the
models or an episode runner; the worker holds those, fans episodes out in lockstep, calls the stage
function and stores what it returns.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from qgmg import config, records, seeds
from qgmg.faults import item_fault
from qgmg.models.checkpoint import DYNAMICS_CKPT, GENERATOR_CKPT


class Worker:
    """A long-lived actor: ``ti.init`` and model loading happen once per process."""

    def __init__(self, cfg_dict: dict, run_uri: str, threads: int = 1, device: str = "cpu"):
        from qgmg.graph import make_resolution
        from qgmg.orchestrate import cap_threads
        from qgmg.sim.runtime import init_taichi
        from qgmg.sim.tree import make_tree
        from qgmg.store import Run

        cap_threads(threads)
        self.cfg = config.from_dict(cfg_dict)
        init_taichi(self.cfg.sim.arch, threads)
        self.run = Run.open(run_uri)
        self.run.writer = _ray_node()  # each record says which node wrote it
        self.tree = make_tree(self.cfg.tree)
        self.resolution = make_resolution(self.tree, self.cfg.graph)
        self.device = device
        self._worlds: dict[int, Any] = {}
        self._models: dict[str, tuple[tuple, Any]] = {}

    # ---------------------------------------------------------------- held state

    def world(self, batch: int):
        """A World of ``batch`` envs, built once per batch size."""
        from qgmg.sim.world import World

        if batch not in self._worlds:
            self._worlds[batch] = World(self.tree, self.cfg.sim, batch)
        return self._worlds[batch]

    def lockstep(self, specs: list, dynamics: Any = None, plan: Any = None) -> list:
        """Closed-loop episodes of ``specs`` (``EpisodeSpec``) in lockstep (``run_lockstep``) on
        this worker's worlds; ``dynamics`` and ``plan`` (a ``PlanConfig``) default to the run's
        model and the config's planner."""
        dynamics = self.dynamics() if dynamics is None else dynamics
        plan = self.cfg.plan if plan is None else plan
        return run_lockstep(self.world, dynamics, specs, plan, self.cfg.ray.lockstep_episodes)

    def _cached(self, name: str, stamp: Any, load):
        """``load()``'s model, kept under ``name`` until ``stamp`` changes (a retrained model
        replaces the cached one)."""
        cached = self._models.get(name)
        if cached is None or cached[0] != stamp:
            self._models[name] = (stamp, load())
        return self._models[name][1]

    def _load(self, name: str, rel: str, loader):
        stamp = self.run.stamp(rel)
        if stamp is None:
            raise FileNotFoundError(f"{rel} is missing from the run: train that model first")

        def load():
            with self.run.local_file(rel) as path:  # the file itself, or a copy from S3
                return loader(path)

        return self._cached(name, stamp, load)

    def dynamics(self, bf16: bool | None = None):
        """The trained GNN behind the planner's Dynamics interface, one copy per precision
        (``bf16`` as ``resolve_bf16`` takes it: None is ``model.bf16`` where native)."""
        from qgmg.models.dynamics import load_dynamics
        from qgmg.models.gnn_dynamics import GNNDynamics
        from qgmg.models.precision import resolve_bf16

        bf16 = resolve_bf16(bf16, self.cfg.model, self.device)

        def load(path: Path):
            model, _cfg, _meta = load_dynamics(path)
            return GNNDynamics(
                model, self.resolution, self.cfg.sim, self.tree, device=self.device, bf16=bf16
            )

        return self._load(f"dynamics bf16={bf16}", DYNAMICS_CKPT, load)

    def stage1_dynamics(self):
        """Stage 1's GNN: float32 unless ``stage1.bf16`` asks for planning's precision (bf16
        rounding swamps the accuracy differences stage 1 ranks resolutions by: see that key).
        Where planning runs float32 anyway, it is planning's own copy."""
        return self.dynamics(None if self.cfg.stage1.bf16 else False)

    def generator(self, path: str | None = None):
        """The trained diffusion model generator: the run's, or the checkpoint file at ``path``
        on this machine (an experiment's retrained one)."""
        from qgmg.models.generator import ModelGenerator

        if path is None:
            return self._load(
                "generator", GENERATOR_CKPT, lambda p: ModelGenerator.load(p, device=self.device)
            )
        return self._cached(
            f"generator {path}",
            os.stat(path).st_mtime_ns,
            lambda: ModelGenerator.load(path, device=self.device),
        )

    def close(self) -> None:
        """End this worker's Taichi cleanly: only then does it write the kernels it compiled to
        the disk cache, so the next pool's workers load them instead of compiling again."""
        from qgmg.sim.runtime import shutdown_taichi

        self._worlds.clear()
        shutdown_taichi()

    def pid(self, _payload: Any = None) -> int:
        """This actor's process id (fault-injection tests kill it)."""
        return os.getpid()

    # ---------------------------------------------------------------- units of work

    def interactions(self, payload: dict) -> dict:
        """One interaction shard: random pushes with random omega, stored as trajectories."""
        from qgmg.interactions import collect_shard, shard_row

        t0 = time.perf_counter()
        sid = payload["shard_id"]
        item_fault(sid)
        world = self.world(payload["batch"])
        arrays, dropped, why = collect_shard(
            world, self.resolution, self.cfg, self.run.seed, sid, payload["n"]
        )
        self.run.write_arrays("interactions", sid, arrays)
        row = shard_row(sid, arrays, dropped, self.run.seed, time.perf_counter() - t0)
        self.run.write_rows("interactions", sid, [row])
        return {"shard_id": sid, "rows": row["rows"], "dropped": dropped, "reasons": why}

    def queries(self, payload: dict) -> dict:
        """One queries shard: the queries of a few trajectories, rolled in one batched world."""
        from qgmg.queries import sample_queries

        sid = payload["shard_id"]
        item_fault(sid)
        ids = payload["trajectory_ids"]
        world = self.world(len(ids))
        sample = sample_queries(world, self.cfg, self.run.seed, ids, payload["stream"])
        # A trajectory may yield no queries (every cut-off unstable or still): an empty shard.
        rows, arrays = records.query_shard(
            sample.queries, sid, self.cfg.tree.seed, self.cfg.plan.delta, world.get_state()
        )
        self.run.write_arrays("queries", sid, arrays)
        self.run.write_rows("queries", sid, rows)
        return {
            "shard_id": sid,
            "queries": len(rows),
            "unstable": sample.n_unstable,
            "unstable_reasons": sample.unstable_reasons,
            "still": sample.n_still,
            "no_start": sample.n_no_start,
        }

    def stage1(self, payload: dict) -> dict:
        """Stage 1 (CMA-ES on dynamics accuracy) for one query."""
        qid = payload["query_id"]
        item_fault(qid)
        res = self.prior(records.query_from(self.run.load_query(qid)))
        self.run.write_rows("stage1", qid, [records.stage1_row(qid, res)])
        return {"query_id": qid, "omega_prior": res.omega_prior.tolist(), "wall_s": res.wall_s}

    def prior(self, query: Any) -> Any:
        """Stage 1's ``Stage1Result`` for one ``Query`` (``query_prior``); nothing stored."""
        from qgmg.optimize.stage1 import query_prior

        return query_prior(query, self.stage1_dynamics(), self.tree, self.cfg, self.run.seed)

    def stage2(self, payload: dict) -> dict:
        """Stage 2 (Algorithm 1, closed-loop MPC in the world) for a group of queries side by
        side: each round runs every query's next candidate, R seeds each, in lockstep."""
        items = payload["queries"]
        for it in items:
            item_fault(it["query_id"])
        ids = [it["query_id"] for it in items]
        queries = [records.query_from(self.run.load_query(q)) for q in ids]
        priors = [np.asarray(it["omega_prior"], np.int8) for it in items]
        t0 = time.perf_counter()
        labels = self.label(queries, priors)
        for q, label in zip(ids, labels, strict=True):
            # Its episodes first, its label last: once the label is committed the query counts
            # as done, so a crash in between reruns it whole (and replaces the episodes).
            self.run.write_rows("stage2_episodes", q, records.stage2_episode_rows(q, label))
            self.run.write_rows("stage2", q, [records.stage2_row(q, label)])
        return {
            "queries": ids,
            "feasible": sum(lab.feasible for lab in labels),
            "n_mpc": sum(lab.result.n_mpc for lab in labels),
            "work_s": time.perf_counter() - t0,
        }

    def label(self, queries: list, priors: list[np.ndarray], run_seed: int | None = None) -> list:
        """Stage 2's labels (``label_queries``) of ``queries`` (``Query``) from their stage-1
        ``priors``, every episode in this worker's lockstep, the evidence rule's removal order
        from ``removal_order``; ``run_seed`` (default the run's) seeds it. Nothing stored."""
        from qgmg.optimize.stage2 import label_queries
        from qgmg.queries import removal_order

        orders = [removal_order(self.tree, self.cfg, q) for q in queries]
        return label_queries(
            self.lockstep,
            queries,
            priors,
            self.cfg.stage2,
            self.run.seed if run_seed is None else run_seed,
            orders=orders,
            # A round as full as one lockstep batch: the searches end at different rounds.
            round_episodes=self.cfg.ray.lockstep_episodes,
        )

    def episode_spec(
        self, query: Any, method: str, omega: Any = None, generator_ckpt: str | None = None
    ) -> Any:
        """The closed-loop episode that evaluates ``method`` on ``query`` (an ``EpisodeSpec``).

        ``generator`` samples omega from the trained model (its time counted as planning),
        ``generator+contact`` adds the segment nearest the capsule to that same sample, and
        ``contact`` picks that segment alone; other methods plan with the given omega. Every
        method plans with the same MPPI noise on a query. ``generator_ckpt`` is a checkpoint
        file to sample from instead of the run's generator.
        """
        from qgmg.planning.episode import EpisodeSpec
        from qgmg.queries import contact_omega

        qid = query.query_id
        mpc_seed = seeds.EVAL_MPC.seed(self.run.seed, qid)
        if method in ("generator", "generator+contact"):
            gen, gcfg = self.generator(generator_ckpt), self.cfg.generator
            # Both generator methods draw the same sample: the hybrid's omega is the paper's
            # plus the contact segment, so the two differ by that segment alone.
            gen_seed = seeds.EVAL_GENERATOR.seed(self.run.seed, qid)
            add_contact = method == "generator+contact"

            def sample(state, goal) -> np.ndarray:
                keep = None
                if add_contact:
                    keep = contact_omega(self.tree, self.cfg, state.pos[0], state.ee_pos[0])
                return gen.plan_omega(
                    state, goal, gcfg.votes, keep, seed=gen_seed, steps=gcfg.sample_steps
                )

            return EpisodeSpec(query.s1, query.sg, None, mpc_seed, generator=sample)
        if method == "contact":  # chosen from this query's start, like the generator
            omega = contact_omega(self.tree, self.cfg, query.s1.pos[0], query.s1.ee_pos[0])
        return EpisodeSpec(query.s1, query.sg, np.asarray(omega, np.int8), mpc_seed)

    def episodes(self, specs: list, alone: bool) -> list:
        """Run episode specs: each planned alone (its planning time the paper's), or side by
        side in lockstep (costs only)."""
        from qgmg.planning.episode import run_episodes

        if not alone:
            return self.lockstep(specs)
        return [
            run_episodes(self.world(1), self.dynamics(), [sp], self.cfg.plan)[0] for sp in specs
        ]

    def evaluate(self, payload: dict) -> dict:
        """Evaluation episodes of held-out queries, each a (query, method) with the methods that
        share its episode (``also``), planned alone or in lockstep (``alone``)."""
        todo = payload["episodes"]
        alone = bool(payload["alone"])
        sids = [records.episode_id(e["query_id"], e["method"]) for e in todo]
        for sid in sids:
            item_fault(sid)
        queries = {}
        for e in todo:
            if e["query_id"] not in queries:
                queries[e["query_id"]] = records.query_from(self.run.load_query(e["query_id"]))
        specs = [self.episode_spec(queries[e["query_id"]], e["method"], e["omega"]) for e in todo]
        done = self.episodes(specs, alone)
        for e, sid, ep in zip(todo, sids, done, strict=True):
            qid, omega = e["query_id"], ep.omegas[0]
            self.run.write_arrays("trajectories", sid, records.episode_arrays([ep]))
            n_vertices = self.resolution.n_vertices(omega)
            # Methods sharing this episode first, its own row last: once that is committed the
            # episode counts as done, so a crash in between reruns it whole.
            for method in (*e.get("also", []), e["method"]):
                row = records.eval_row(qid, method, omega, ep, n_vertices, sid, sid, alone)
                self.run.write_rows("eval", records.episode_id(qid, method), [row])
        return {"episodes": sids, "final_cost": [ep.final_cost for ep in done]}


def run_lockstep(
    world: Callable[[int], Any], dynamics: Any, specs: list, plan: Any, e_max: int
) -> list:
    """Closed-loop episodes of ``specs``, ``e_max`` (``ray.lockstep_episodes``) at a time side by
    side, results in their order. ``world(batch)`` gives a World of that many envs; batches come
    in powers of two (each size is compiled once), the envs beyond a group idling."""
    from qgmg.planning.episode import run_episodes

    out = []
    for i in range(0, len(specs), e_max):
        group = specs[i : i + e_max]
        size = min(1 << (len(group) - 1).bit_length(), max(e_max, 1))
        out += run_episodes(world(max(size, len(group))), dynamics, group, plan)
    return out


def _ray_node() -> str | None:
    """The Ray node this process runs on, or None outside Ray."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
    except Exception:  # no Ray, or no runtime context: the records just do not say
        return None
