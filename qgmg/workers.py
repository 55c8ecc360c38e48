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

    def _load(self, name: str, rel: str, loader):
        stamp = self.run.stamp(rel)  # a retrained model replaces the cached one
        if stamp is None:
            raise FileNotFoundError(f"{rel} is missing from the run: train that model first")
        cached = self._models.get(name)
        if cached is None or cached[0] != stamp:
            with self.run.local_file(rel) as path:  # the file itself, or a copy from S3
                self._models[name] = (stamp, loader(path))
        return self._models[name][1]

    def dynamics(self):
        """The trained GNN behind the planner's Dynamics interface."""
        from qgmg.models.dynamics import GNNDynamics, load_dynamics

        def load(path: Path):
            model, _cfg, _meta = load_dynamics(path)
            return GNNDynamics(model, self.resolution, self.cfg.sim, self.tree, device=self.device)

        return self._load("dynamics", DYNAMICS_CKPT, load)

    def generator(self):
        """The trained diffusion model generator."""
        from qgmg.models.generator import ModelGenerator

        return self._load(
            "generator", GENERATOR_CKPT, lambda p: ModelGenerator.load(p, device=self.device)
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
        arrays = collect_interactions(world, self.resolution, self.cfg, rng, payload["n"])
        dropped = int(arrays.pop("n_unstable")) + int(arrays.pop("n_no_start"))
        n_traj, steps = arrays["actions"].shape[:2]
        rec = self.run.write_arrays("interactions", sid, arrays)
        row = {
            "shard_id": sid,
            "rows": int(n_traj * steps),
            "path": rec.path,
            "dropped_unstable": dropped,
            "n_trajectories": int(n_traj),
            "seed": seeds.derive(self.run.seed, "interactions", sid),
            "wall_s": time.perf_counter() - t0,
        }
        self.run.write_rows("interactions", sid, [row])
        return {"shard_id": sid, "rows": row["rows"], "dropped": dropped}

    def queries(self, payload: dict) -> dict:
        """One queries shard: the queries of a few trajectories, rolled in one batched world."""
        from qgmg.queries import sample_queries

        sid = payload["shard_id"]
        item_fault(sid)
        ids = payload["trajectory_ids"]
        world = self.world(len(ids))
        sample = sample_queries(world, self.cfg, self.run.seed, ids)
        split = {int(t): payload["split"][str(t)] for t in ids}
        # A trajectory may yield no queries (every cut-off unstable or still): an empty shard.
        rows, arrays = records.query_shard(
            sample.queries, sid, split, self.cfg.tree.seed, self.cfg.plan.delta, world.get_state()
        )
        self.run.write_arrays("queries", sid, arrays)
        self.run.write_rows("queries", sid, rows)
        return {
            "shard_id": sid,
            "queries": len(rows),
            "unstable": sample.n_unstable,
            "still": sample.n_still,
            "no_start": sample.n_no_start,
        }

    def stage1(self, payload: dict) -> dict:
        """Stage 1 (CMA-ES on dynamics accuracy) for one query."""
        from qgmg.optimize.stage1 import stage1

        qid = payload["query_id"]
        item_fault(qid)
        query = records.query_from(self.run.load_query(qid))
        res = stage1(query, self.dynamics(), self.cfg, seeds.derive(self.run.seed, "stage1", qid))
        self.run.write_rows("stage1", qid, [records.stage1_row(qid, res)])
        return {"query_id": qid, "omega_prior": res.omega_prior.tolist(), "wall_s": res.wall_s}

    def stage2(self, payload: dict) -> dict:
        """Stage 2 (Algorithm 1, closed-loop MPC in the world) for one query."""
        from qgmg.optimize.stage2 import stage2
        from qgmg.planning.episode import run_episode

        qid = payload["query_id"]
        item_fault(qid)
        query = records.query_from(self.run.load_query(qid))
        prior = np.asarray(payload["omega_prior"], np.int8)
        world, dyn = self.world(1), self.dynamics()
        # Common random numbers: every candidate omega plans with the same MPPI noise, so
        # their costs differ by the resolution and not by the draw.
        mpc_seed = seeds.derive(self.run.seed, "stage2-mpc", qid)

        work = [0.0]  # seconds inside episodes: simulation and model work

        def evaluate(omega: np.ndarray) -> float:
            ep = run_episode(world, dyn, query.s1, query.sg, omega, self.cfg.plan, seed=mpc_seed)
            work[0] += ep.wall_s
            return ep.final_cost

        res = stage2(evaluate, prior, self.cfg.stage2, seeds.derive(self.run.seed, "stage2", qid))
        self.run.write_rows("stage2", qid, [records.stage2_row(qid, res)])
        return {
            "query_id": qid,
            "omega_star": res.omega_star.tolist(),
            "n_mpc": res.n_mpc,
            "work_s": work[0],
        }

    def episode(self, query: Any, method: str, omega: Any = None) -> tuple[np.ndarray, Any]:
        """One closed-loop episode of ``query`` planned with ``method``: (its omega, episode).

        ``generator`` samples omega from the trained model (its time counted as planning) and
        ``contact`` picks it from the query's start; other methods plan with the given omega.
        """
        from qgmg.planning.episode import run_episode
        from qgmg.queries import contact_omega

        qid = query.query_id
        world, dyn = self.world(1), self.dynamics()
        mpc_seed = seeds.derive(self.run.seed, "eval-mpc", qid)  # the same noise for every method
        if method == "generator":
            gen = self.generator()
            gen_seed = seeds.derive(self.run.seed, "eval-generator", qid)

            def sample(state, goal) -> np.ndarray:
                omegas, _s = gen.sample(state, goal, 1, seed=gen_seed)
                return omegas[0]

            ep = run_episode(
                world, dyn, query.s1, query.sg, None, self.cfg.plan, seed=mpc_seed, generator=sample
            )
            return ep.omegas[0], ep
        if method == "contact":  # chosen from this query's start, like the generator
            omega = contact_omega(self.tree, self.cfg, query.s1.pos[0], query.s1.ee_pos[0])
        else:
            omega = np.asarray(omega, np.int8)
        ep = run_episode(world, dyn, query.s1, query.sg, omega, self.cfg.plan, seed=mpc_seed)
        return omega, ep

    def evaluate(self, payload: dict) -> dict:
        """One evaluation episode: a held-out query planned with one method's omega."""
        qid, method = payload["query_id"], payload["method"]
        sid = f"{qid}--{method}"
        item_fault(sid)
        query = records.query_from(self.run.load_query(qid))
        omega, ep = self.episode(query, method, payload["omega"])
        self.run.write_arrays("trajectories", sid, records.episode_arrays([ep]))
        n_vertices = self.resolution.n_vertices(omega)
        # Methods sharing this episode first, the item's own row last: once it is committed the
        # item counts as done, so a crash in between reruns the whole item.
        for other in payload.get("also", []):
            row = records.eval_row(qid, other, omega, ep, n_vertices, sid)
            self.run.write_rows("eval", f"{qid}--{other}", [row])
        row = records.eval_row(qid, method, omega, ep, n_vertices, sid)
        self.run.write_rows("eval", sid, [row])
        return {"shard_id": sid, "final_cost": ep.final_cost, "planning_s": ep.planning_s}

    def fresh_queries(self, payload: dict) -> list[dict]:
        """Every method on the queries of a trajectory outside the run (drawn as the run's are,
        from its seed): one row per (query, method), nothing stored."""
        from qgmg.queries import sample_trajectory_queries

        tid = int(payload["trajectory_id"])
        sample = sample_trajectory_queries(self.world(1), self.cfg, self.run.seed, tid)
        rows = []
        for query in sample.queries:
            for method, also in payload["groups"]:  # pipeline.episode_groups
                omega, ep = self.episode(query, method, payload["omegas"].get(method))
                rows += [
                    {
                        "query_id": query.query_id,
                        "method": m,
                        "omega": [int(v) for v in omega],
                        "final_cost": float(ep.final_cost),
                        "planning_s": float(ep.planning_s),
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
