"""Ray worker actors: each holds a Taichi world, the tree and loaded models, and runs whole units.

One remote call is one unit of work (an interaction shard, a queries shard, one query's stage 1 or
stage 2, one evaluation episode), never a horizon step. Every unit persists its own result through
the store and returns small metadata. Seeds come from the run seed and the item id, so a retried
unit recomputes exactly what the first attempt would have.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from qgmg import config as C
from qgmg import records, seeds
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
        self.cfg = C.from_dict(cfg_dict)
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
        """Closed-loop episodes of ``specs`` (``EpisodeSpec``), ``ray.lockstep_episodes`` at a
        time side by side, in that order. Worlds come in powers of two (each batch size is
        compiled once), the envs beyond a group idling. ``dynamics`` and ``plan`` (a
        ``PlanConfig``) default to the run's model and the config's planner."""
        from qgmg.planning.episode import run_episodes

        dynamics = self.dynamics() if dynamics is None else dynamics
        plan = self.cfg.plan if plan is None else plan
        e_max = self.cfg.ray.lockstep_episodes
        out = []
        for i in range(0, len(specs), e_max):
            group = specs[i : i + e_max]
            size = min(1 << (len(group) - 1).bit_length(), max(e_max, 1))
            out += run_episodes(self.world(max(size, len(group))), dynamics, group, plan)
        return out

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
        from qgmg.models.dynamics import GNNDynamics, load_dynamics, resolve_bf16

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
        from qgmg.interactions import collect_interactions

        t0 = time.perf_counter()
        sid = payload["shard_id"]
        item_fault(sid)
        world = self.world(payload["batch"])
        rng = seeds.rng(self.run.seed, "interactions", sid)
        reasons: dict[str, int] = {}
        arrays = collect_interactions(
            world, self.resolution, self.cfg, rng, payload["n"], reasons=reasons
        )
        no_start = int(arrays.pop("n_no_start"))
        dropped = int(arrays.pop("n_unstable")) + no_start
        n_traj, steps = arrays["actions"].shape[:2]
        self.run.write_arrays("interactions", sid, arrays)
        seed = seeds.derive(self.run.seed, "interactions", sid)
        row = records.interactions_row(sid, n_traj, steps, dropped, seed, time.perf_counter() - t0)
        self.run.write_rows("interactions", sid, [row])
        why = {**reasons, **({"no_start": no_start} if no_start else {})}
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
        """Stage 1's ``Stage1Result`` for one ``Query``; nothing stored."""
        from qgmg.optimize.stage1 import stage1

        keep = None
        if self.cfg.stage1.keep_contact:
            from qgmg.queries import contact_omega

            keep = contact_omega(self.tree, self.cfg, query.s1.pos[0], query.s1.ee_pos[0])
        seed = seeds.derive(self.run.seed, "stage1", query.query_id)
        return stage1(query, self.stage1_dynamics(), self.cfg, seed, keep)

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
        cfg = self.cfg.stage2
        for q, label in zip(ids, labels, strict=True):
            self.run.write_rows("stage2", q, [records.stage2_row(q, label, cfg.seeds)])
        return {
            "queries": ids,
            "feasible": sum(lab.feasible for lab in labels),
            "n_mpc": sum(lab.result.n_mpc for lab in labels) * cfg.seeds,
            "work_s": time.perf_counter() - t0,
        }

    def label(self, queries: list, priors: list[np.ndarray]) -> list:
        """Algorithm 1 for ``queries`` (``Query``) from their stage-1 ``priors``, side by side
        (``stage2_queries``), every episode in lockstep; nothing stored."""
        from qgmg.optimize.stage2 import stage2_queries
        from qgmg.planning.episode import EpisodeSpec

        cfg = self.cfg.stage2
        ids = [q.query_id for q in queries]
        # Common random numbers: every candidate of a query plans with the same R MPPI seeds, so
        # their costs differ by the resolution and not by the draw. (Seed 0 is the one a single
        # episode per candidate always used.)
        mpc = [
            [seeds.derive(self.run.seed, "stage2-mpc", q)]
            + [seeds.derive(self.run.seed, "stage2-mpc", q, r) for r in range(1, cfg.seeds)]
            for q in ids
        ]

        def run_candidates(asks: list[tuple[int, np.ndarray]]) -> list[tuple[float, float]]:
            specs = [
                EpisodeSpec(queries[i].s1, queries[i].sg, omega, seed=s)
                for i, omega in asks
                for s in mpc[i]
            ]
            eps = self.lockstep(specs)
            r = cfg.seeds
            return [
                (
                    float(np.mean([e.final_cost for e in eps[j * r : (j + 1) * r]])),
                    eps[j * r].nothing_cost,
                )
                for j in range(len(asks))
            ]

        return stage2_queries(
            run_candidates, priors, cfg, [seeds.derive(self.run.seed, "stage2", q) for q in ids]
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
        mpc_seed = seeds.derive(self.run.seed, "eval-mpc", qid)
        if method in ("generator", "generator+contact"):
            gen, gcfg = self.generator(generator_ckpt), self.cfg.generator
            # Both generator methods draw the same sample: the hybrid's omega is the paper's
            # plus the contact segment, so the two differ by that segment alone.
            gen_seed = seeds.derive(self.run.seed, "eval-generator", qid)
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

    def audit(self, payload: dict) -> list[dict]:
        """A label audit of training queries: each query's omega* and full resolution 1^K
        re-run with R fresh MPPI seeds that stage 2 never used, in lockstep; nothing stored."""
        from qgmg.planning.episode import EpisodeSpec

        ids, r = payload["query_ids"], int(payload["seeds"])
        full = np.ones(self.tree.n_segments, np.int8)
        plan = []
        for q in ids:
            query = records.query_from(self.run.load_query(q))
            star = np.asarray(payload["omega_star"][q], np.int8)
            for name, omega in (("star", star), ("full", full)):
                for i in range(r):
                    seed = seeds.derive(self.run.seed, "audit-mpc", q, i)
                    plan.append((q, name, EpisodeSpec(query.s1, query.sg, omega, seed)))
        eps = self.lockstep([sp for _q, _n, sp in plan])
        return [
            {"query_id": q, "omega": name, "final_cost": float(ep.final_cost)}
            for (q, name, _sp), ep in zip(plan, eps, strict=True)
        ]

    def fresh_queries(self, payload: dict) -> list[dict]:
        """Every method on the queries of one trajectory of the payload's stream (drawn from the
        run's seed): one row per (query, method), nothing
        stored. The episodes are planned alone (``alone``: planning times) or in lockstep (costs
        only); the generators sample from the payload's ``generator`` checkpoint, if it names one.
        """
        from qgmg.queries import sample_trajectory_queries

        tid = int(payload["trajectory_id"])
        sample = sample_trajectory_queries(
            self.world(1), self.cfg, self.run.seed, tid, payload["stream"]
        )
        plan = [(q, m, also) for q in sample.queries for m, also in payload["groups"]]
        gen = payload.get("generator")
        specs = [self.episode_spec(q, m, payload["omegas"].get(m), gen) for q, m, _also in plan]
        alone = bool(payload.get("alone", True))
        rows = []
        for (query, method, also), ep in zip(plan, self.episodes(specs, alone), strict=True):
            rows += [
                {
                    "query_id": query.query_id,
                    "method": m,
                    "omega": [int(v) for v in ep.omegas[0]],
                    "final_cost": float(ep.final_cost),
                    "nothing_cost": float(ep.nothing_cost),
                    "planning_s": float(ep.planning_s) if alone else None,
                }
                for m in (method, *also)
            ]
        return rows


def _ray_node() -> str | None:
    """The Ray node this process runs on, or None outside Ray."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
    except Exception:  # no Ray, or no runtime context: the records just do not say
        return None
