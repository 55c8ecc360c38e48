"""Domain objects <-> store rows and arrays (the one place that knows both shapes).

Queries, stage results and episodes are plain dataclasses in their own modules; the store holds
Parquet rows and Zarr arrays declared in ``data_schema/``. These functions translate between them
so workers and trainers never assemble column names by hand.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from qgmg.sim.state import State
from qgmg.store.errors import StoreError

if TYPE_CHECKING:
    from qgmg.optimize.stage1 import Stage1Result
    from qgmg.optimize.stage2 import Stage2Label
    from qgmg.planning.episode import EpisodeResult
    from qgmg.queries import Query
    from qgmg.store import Run

STATE_FIELDS = ("pos", "vel", "ee_pos", "ee_hist", "vel_hist")


def state_arrays(prefix: str, states: list[State]) -> dict[str, np.ndarray]:
    """B=1 states stacked into ``{prefix}_pos`` (N, P, 3), ``{prefix}_vel`` ... arrays."""
    return {f"{prefix}_{f}": np.concatenate([getattr(s, f) for s in states]) for f in STATE_FIELDS}


def state_from(record: dict[str, Any], prefix: str) -> State:
    """The B=1 State stored under ``prefix`` in one query record (``Run.load_query`` output)."""
    return State(**{f: np.asarray(record[f"{prefix}_{f}"])[None] for f in STATE_FIELDS})


def query_shard(
    queries: list[Query],
    shard_id: str,
    tree_id: int,
    delta: float,
    like: State,
) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    """The ``queries`` rows and arrays of one shard (each row's split is its query's stream);
    ``delta`` (``plan.delta``, m) is the displacement past which a particle counts as moved.

    Trajectories may yield no queries at all (every push unstable or still): then the shard is
    empty, its arrays shaped like the state ``like`` with no samples."""
    t_max = max((len(q.actions) for q in queries), default=1)
    rows, actions = [], np.zeros((len(queries), t_max, 3), np.float32)
    for i, q in enumerate(queries):
        disp = np.linalg.norm(q.sg.pos[0] - q.s1.pos[0], axis=1)
        actions[i, : len(q.actions)] = q.actions
        rows.append(
            {
                "query_id": q.query_id,
                "run_seed": int(q.seed),
                "tree_id": int(tree_id),
                "trajectory_id": int(q.trajectory_id),
                "t_window": int(q.t_window),
                "query_class": [int(k) for k in q.query_class],
                "query_class_label": q.label,
                "target": int(q.target),
                "moved_fraction": float((disp > delta).mean()),  # eq. 1's moved particles
                "max_displacement": float(disp.max()),
                "split": q.split,
                "array_shard": shard_id,
                "array_index": i,
            }
        )
    none = [like.select(slice(0, 0))]
    arrays = {
        **state_arrays("s1", [q.s1 for q in queries] or none),
        **state_arrays("sg", [q.sg for q in queries] or none),
        "actions": actions,
        "action_len": np.array([len(q.actions) for q in queries], np.int32),
    }
    return rows, arrays


def episode_id(query_id: str, method: str) -> str:
    """The id of a (query, method) evaluation episode and its shards, '<query>--<method>', with a
    method's '+' spelled '-and-' (shard ids are plain file and object names)."""
    return f"{query_id}--{method.replace('+', '-and-')}"


def episode_method(episode: str) -> str:
    """The method an ``episode_id`` names."""
    return episode.rsplit("--", 1)[1].replace("-and-", "+")


def query_from(record: dict[str, Any]) -> Query:
    """A Query rebuilt from ``Run.load_query`` output."""
    from qgmg.queries import Query

    return Query(
        query_id=record["query_id"],
        trajectory_id=int(record["trajectory_id"]),
        t_window=int(record["t_window"]),
        s1=state_from(record, "s1"),
        sg=state_from(record, "sg"),
        actions=np.asarray(record["actions"], np.float32),
        query_class=tuple(int(k) for k in record["query_class"]),
        label=record["query_class_label"],
        target=int(record["target"]),
        seed=int(record["run_seed"]),
        split=str(record["split"]),
    )


def interactions_row(
    shard_id: str, n_trajectories: int, steps: int, dropped: int, seed: int, wall_s: float
) -> dict[str, Any]:
    """The interactions table's row of one array shard. ``path`` names the shard, not one write
    of it: a write's folder carries a random commit id, and a healed shard must keep the table's
    content (its digest, and so the identity of every stage built on it)."""
    return {
        "shard_id": shard_id,
        "rows": int(n_trajectories * steps),
        "path": f"interactions/{shard_id}",
        "dropped_unstable": int(dropped),
        "n_trajectories": int(n_trajectories),
        "seed": int(seed),
        "wall_s": float(wall_s),
    }


def stage1_row(query_id: str, res: Stage1Result) -> dict[str, Any]:
    """One ``stage1`` row."""
    return {
        "query_id": query_id,
        "omega_prior": [int(v) for v in res.omega_prior],
        "best_objective": float(res.best_objective),
        "evaluations": int(res.n_evaluations),
        "generations": int(res.generations),
        "wall_s": float(res.wall_s),
        "trace": [float(v) for v in res.trace],
    }


def stage2_row(query_id: str, label: Stage2Label) -> dict[str, Any]:
    """One ``stage2`` row (the whole history of decisions included)."""
    res = label.result
    return {
        "query_id": query_id,
        "omega_star": [int(v) for v in res.omega_star],
        "c_star": float(res.c_star),
        "history": [
            {
                "omega": [int(v) for v in s.omega],
                "cost": float(s.cost),
                "accepted": bool(s.accepted),
                "episodes": int(s.episodes),
                "upper": float(s.upper) if math.isfinite(s.upper) else None,
            }
            for s in res.history
        ],
        "feasible": bool(label.feasible),
        "reason": label.reason,
        "seeds": int(res.n_seeds),
        "prior_cost": float(label.prior_cost),
        "nothing_cost": float(label.nothing_cost),
        "stop_reason": res.stop_reason,
        "n_mpc": int(res.n_mpc),
        "wall_s": float(res.wall_s),
        "traj_shard": None,
        "traj_index": None,
    }


def stage2_episode_rows(query_id: str, label: Stage2Label) -> list[dict[str, Any]]:
    """The ``stage2_episodes`` rows of one query: every episode its stage 2 ran, in order."""
    return [
        {
            "query_id": query_id,
            "episode": i,
            "omega": [int(v) for v in e.omega],
            "seed": int(label.seeds[e.seed_index]),
            "seed_index": int(e.seed_index),
            "cost": float(e.cost),
            "planning_s": float(e.planning_s),
            "reference": bool(e.reference),
        }
        for i, e in enumerate(label.episodes)
    ]


def episode_arrays(episodes: list[EpisodeResult]) -> dict[str, np.ndarray]:
    """Executed trajectories of some episodes as one ``trajectories`` shard (padded to max T)."""
    t = max(len(e.actions) for e in episodes)
    n, p = len(episodes), episodes[0].positions.shape[1]
    pos = np.zeros((n, t + 1, p, 3), np.float32)
    ee = np.zeros((n, t + 1, 3), np.float32)
    acts = np.zeros((n, t, 3), np.float32)
    cost = np.full((n, t + 1), np.nan)
    for i, e in enumerate(episodes):
        m = len(e.actions)
        pos[i, : m + 1], ee[i, : m + 1], acts[i, :m] = e.positions, e.ee_path, e.actions
        cost[i, : m + 1] = e.cost_per_step
    length = np.array([len(e.actions) for e in episodes], np.int32)
    out = {"pos": pos, "ee_pos": ee, "actions": acts, "length": length, "cost": cost}
    if all(e.plans is not None for e in episodes):  # what a viewer draws: the plan per replan
        out.update(_plan_arrays(episodes))
    return out


def _plan_arrays(episodes: list[EpisodeResult]) -> dict[str, np.ndarray]:
    """The optional plan arrays of a ``trajectories`` shard (padded to the most replans)."""
    r = max(len(e.plans) for e in episodes)
    n, h, k = len(episodes), episodes[0].plans.shape[1], episodes[0].omegas.shape[1]
    plans = np.zeros((n, r, h, 3), np.float32)
    steps = np.zeros((n, r), np.int32)
    omega = np.zeros((n, r, k), np.int8)
    for i, e in enumerate(episodes):
        m = len(e.plans)
        plans[i, :m], steps[i, :m], omega[i, :m] = e.plans, e.plan_steps, e.omegas
    n_plans = np.array([len(e.plans) for e in episodes], np.int32)
    return {"n_plans": n_plans, "plan_step": steps, "plans": plans, "plan_omega": omega}


def eval_row(
    query_id: str,
    method: str,
    omega: np.ndarray,
    ep: EpisodeResult,
    n_vertices: int,
    traj_shard: str | None,
    episode: str,
    planned_alone: bool,
) -> dict[str, Any]:
    """One ``eval`` row for a (query, method) from ``episode`` (shared by the methods with the
    same omega); its times only if it was planned alone."""
    return {
        "query_id": query_id,
        "method": method,
        "omega": [int(v) for v in omega],
        "final_cost": float(ep.final_cost),
        "nothing_cost": float(ep.nothing_cost),
        "planning_s": float(ep.planning_s) if planned_alone else None,
        "generator_s": float(ep.generator_s) if planned_alone else None,
        "episode_s": float(ep.wall_s),
        "episode": episode,
        "planned_alone": bool(planned_alone),
        "n_vertices": int(n_vertices),
        "traj_shard": traj_shard,
        "traj_index": 0 if traj_shard else None,
    }


def labels_view(run: Run, feasible_only: bool = True, extra: tuple[str, ...] = ()) -> pa.Table:
    """The labels of a run: queries joined with stage 2 on query_id, every queries column plus
    omega_star and c_star, for the feasible queries only (an infeasible one has a stage-2
    row but no label; schema v1 knew no such thing, so all of a v1 run's rows are labels).

    Only table rows are read, never arrays (``qgmg.data.LabelDataset`` reads those lazily
    over this view). ``feasible_only`` False keeps the infeasible queries too; ``extra``
    appends those stage-2 columns the run's schema has (e.g. ``prior_cost``)."""
    queries = run.read_table("queries")
    columns = run.schema.table("stage2").column_names
    feasible = "feasible" in columns
    more = [c for c in extra if c in columns and c not in ("omega_star", "c_star")]
    stage2 = run.read_table(
        "stage2",
        columns=["query_id", "omega_star", "c_star", *more],
        filters=pc.field("feasible") if feasible and feasible_only else None,
    )
    keys = stage2.column("query_id")
    if pc.count_distinct(keys).as_py() != len(keys):
        counts = pc.value_counts(keys).to_pylist()
        dup = next(c["values"] for c in counts if c["counts"] > 1)
        raise StoreError(f"stage2 has more than one row for query_id {dup!r}")
    # An index join: Arrow's hash join cannot carry list columns such as omega_star.
    idx = pc.index_in(queries.column("query_id"), value_set=keys)
    keep = pc.is_valid(idx)
    view = queries.filter(keep)
    take = idx.filter(keep)
    for col in ("omega_star", "c_star", *more):
        view = view.append_column(stage2.schema.field(col), stage2.column(col).take(take))
    return view
