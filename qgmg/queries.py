"""Planning queries (s_1, s_G, actions) cut from random end-effector pushes (paper: "Planning query
generation").

A trajectory is a random push (``qgmg.sim.push``, ``config.push.queries``): it picks a free target
particle and a direction, starts the capsule clear of the whole tree a small gap behind the
target, approaches along the direction and then pushes on (turned by a random angle) at a pace
that spreads the push depth over the rest of the trajectory. Several
queries come from one trajectory: s_1 is the state at step 0 (tree at rest, capsule at its start),
s_G the state after T_window actions, with those actions. Trajectories whose world goes unstable
and queries whose goal barely moves are dropped and counted.

Trajectories come in three streams (``STREAMS``): training, validation and test. Trajectory i of
a stream draws from its own Generator, seeded by (seed, "<stream>-trajectories", i), so no count
or fraction in the config moves a query from one stream to another, and the world's envs are
independent and bit-reproducible, so a trajectory's queries do not depend on which other
trajectories share its batch. A query's id is "<stream>-<i>-<t_window>".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from qgmg import seeds
from qgmg.config import Config
from qgmg.sim.capsule import nearest_particle
from qgmg.sim.push import sample_push

if TYPE_CHECKING:
    from qgmg.sim.state import State
    from qgmg.sim.tree import Tree
    from qgmg.sim.world import World
    from qgmg.store import Run


@dataclass
class Query:
    """One planning query: reach ``sg`` from ``s1``; ``actions`` produced ``sg`` in the world."""

    query_id: str  # "<split>-<trajectory_id>-<t_window>", unique within a run
    trajectory_id: int  # the trajectory's index within its stream
    t_window: int  # cut-off: sg is the state after this many actions
    s1: State  # B=1, trajectory step 0
    sg: State  # B=1, after ``t_window`` actions
    actions: np.ndarray  # (t_window, 3) float32 end-effector displacements, within max_action
    query_class: tuple[int, ...]  # sorted segments that move most between s1 and sg
    label: str  # the class as text, e.g. "4-5-6"
    target: int  # particle the trajectory was aimed at
    seed: int  # the run seed the trajectory was drawn with
    split: str = "train"  # the stream the trajectory was drawn from (STREAMS)


@dataclass
class QuerySample:
    """Queries of some trajectories and what was dropped on the way."""

    queries: list[Query] = field(default_factory=list)
    n_trajectories: int = 0  # trajectories attempted
    n_unstable: int = 0  # trajectories dropped: the world went unstable before the last cut-off
    n_still: int = 0  # queries dropped: no particle moved more than plan.delta by the cut-off
    n_no_start: int = 0  # trajectories dropped: no clear start in push.queries.max_tries
    # n_unstable by reason (qgmg.sim.world.UNSTABLE_REASONS: nonfinite, speed, energy)
    unstable_reasons: dict[str, int] = field(default_factory=dict)

    def extend(self, other: QuerySample) -> None:
        """Add another sample's queries and counts to this one."""
        self.queries.extend(other.queries)
        self.n_trajectories += other.n_trajectories
        self.n_unstable += other.n_unstable
        self.n_still += other.n_still
        self.n_no_start += other.n_no_start
        for name, n in other.unstable_reasons.items():
            self.unstable_reasons[name] = self.unstable_reasons.get(name, 0) + n


@dataclass(frozen=True)
class TrajectoryPlan:
    """The drawn, not yet simulated, part of one trajectory."""

    trajectory_id: int
    target: int
    start: np.ndarray  # (3,) capsule centre at step 0
    actions: np.ndarray  # (queries.trajectory_steps, 3) float32
    windows: tuple[int, ...]  # sorted distinct cut-offs


STREAMS: tuple[str, ...] = ("train", "validation", "test")
# The streams a run stores: training queries (labelled) and test queries (the evaluation's). The
# validation stream is drawn by ``benchmarks.fresh_queries`` for tuning, never stored.
STORED_STREAMS: tuple[str, ...] = ("train", "test")


def check_stream(stream: str) -> str:
    """``stream`` if it is one of STREAMS, else a ValueError naming them."""
    if stream not in STREAMS:
        raise ValueError(f"query stream {stream!r}: expected one of {', '.join(STREAMS)}")
    return stream


def stream_size(cfg: Config, stream: str) -> int:
    """Trajectories of ``stream`` in the config (queries.n_<stream>_trajectories)."""
    q = cfg.queries
    return {
        "train": q.n_train_trajectories,
        "validation": q.n_val_trajectories,
        "test": q.n_test_trajectories,
    }[check_stream(stream)]


def query_id(stream: str, trajectory_id: int, t_window: int) -> str:
    """The id of a query: "<stream>-<trajectory index>-<t_window>"."""
    return f"{stream}-{int(trajectory_id)}-{int(t_window)}"


def trajectory_of(qid: str) -> str:
    """The trajectory a query id names ("train-12" of "train-12-17"; "12" of an old "12-17")."""
    return qid.rsplit("-", 1)[0]


def query_ids(run: Run, split: str) -> list[str]:
    """The ids of a split's stored queries, by trajectory and cut-off."""
    t = run.read_table(
        "queries", filters=f"split = '{split}'", columns=["query_id", "trajectory_id", "t_window"]
    )
    keys = zip(
        t.column("trajectory_id").to_pylist(),
        t.column("t_window").to_pylist(),
        t.column("query_id").to_pylist(),
        strict=True,
    )
    return [q for _t, _w, q in sorted(keys)]


def trajectory_rng(seed: int, trajectory_id: int, stream: str = "train") -> np.random.Generator:
    """The Generator of one trajectory of a stream, independent of every other trajectory."""
    if seed < 0 or trajectory_id < 0:
        raise ValueError(f"seed and trajectory_id must be >= 0, got {seed}, {trajectory_id}")
    check_stream(stream)
    return seeds.TRAJECTORY.rng(seed, int(trajectory_id), stream=stream)


def contact_omega(tree: Tree, cfg: Config, s1_pos: np.ndarray, ee_pos: np.ndarray) -> np.ndarray:
    """The ``contact`` baseline: (K,) int8 with only the segment nearest the capsule at full
    resolution (the segment of the particle closest to its axis in s1)."""
    sim = cfg.sim
    pos = np.asarray(s1_pos, np.float64)
    if pos.shape != (tree.n_particles, 3):
        raise ValueError(
            f"s1 positions must be (P, 3) with P = {tree.n_particles}, got {pos.shape}"
        )
    nearest = nearest_particle(pos, ee_pos, sim.capsule_axis, sim.capsule_half_length)
    omega = np.zeros(tree.n_segments, np.int8)
    omega[int(tree.segment[nearest])] = 1
    return omega


def removal_order(tree: Tree, cfg: Config, query: Query) -> np.ndarray:
    """The K segments least important first: the evidence rule of stage 2 tries removing them
    in this order. A segment's importance is the largest displacement of its particles from s1
    to sG (what the plan must reproduce); the contact segment (``contact_omega``) comes last,
    since the capsule acts on it first whatever the goal."""
    s1, sg = np.asarray(query.s1.pos[0], np.float64), np.asarray(query.sg.pos[0], np.float64)
    moved = np.linalg.norm(sg - s1, axis=1)
    importance = np.zeros(tree.n_segments)
    np.maximum.at(importance, np.asarray(tree.segment), moved)
    importance[np.argmax(contact_omega(tree, cfg, s1, query.s1.ee_pos[0]))] = np.inf
    return np.argsort(importance, kind="stable").astype(np.int64)


def plan_trajectory(
    tree: Tree, cfg: Config, seed: int, trajectory_id: int, stream: str = "train"
) -> TrajectoryPlan | None:
    """Draw one trajectory's target, start, actions and cut-offs; None if no clear start exists.

    The push is ``config.push.queries``: clear when every particle is at least its clearance
    outside the capsule and the capsule is above the ground (z = 0) at the start and at the
    path's end. The cut-offs come after it from the same Generator.
    """
    q = cfg.queries
    rng = trajectory_rng(seed, trajectory_id, stream)
    push = sample_push(tree, cfg.sim, cfg.push.queries, int(q.trajectory_steps), rng)
    if push is None:
        return None
    span = np.arange(q.t_window_min, q.t_window_max + 1)
    windows = np.sort(rng.choice(span, size=q.queries_per_trajectory, replace=False))
    return TrajectoryPlan(
        trajectory_id=int(trajectory_id),
        target=push.target,
        start=push.start,
        actions=push.actions,
        windows=tuple(int(w) for w in windows),
    )


def query_class(
    s1_pos: np.ndarray, sg_pos: np.ndarray, segment: np.ndarray, n_segments: int, frac: float
) -> tuple[tuple[int, ...], str]:
    """Segments whose mean particle displacement exceeds ``frac`` of the largest one's.

    Returns the sorted tuple and its label ("4-5-6"); segments are the tree's labels in [0, K).
    """
    disp = np.linalg.norm(np.asarray(sg_pos, np.float64) - np.asarray(s1_pos, np.float64), axis=1)
    seg = np.asarray(segment, dtype=np.int64)
    if disp.shape != seg.shape:
        raise ValueError(f"query_class: {disp.shape[0]} displacements for {seg.shape[0]} labels")
    total = np.bincount(seg, weights=disp, minlength=n_segments)
    count = np.bincount(seg, minlength=n_segments)
    mean = np.divide(total, count, out=np.zeros(n_segments), where=count > 0)
    top = mean.max()
    if top <= 0:
        return (), ""
    cls = tuple(int(k) for k in np.flatnonzero(mean >= frac * top))
    return cls, "-".join(str(k) for k in cls)


def sample_queries(
    world: World, cfg: Config, seed: int, trajectory_ids: Sequence[int], stream: str = "train"
) -> QuerySample:
    """Queries of the given trajectories of ``stream``, rolled ``world.batch`` at a time."""
    ids = [int(i) for i in trajectory_ids]
    if len(set(ids)) != len(ids):
        raise ValueError("sample_queries: trajectory_ids must be distinct")
    check_stream(stream)
    out = QuerySample()
    for c0 in range(0, len(ids), world.batch):
        out.extend(_sample_chunk(world, cfg, seed, ids[c0 : c0 + world.batch], stream))
    return out


def sample_trajectory_queries(
    world: World, cfg: Config, seed: int, trajectory_id: int, stream: str = "train"
) -> QuerySample:
    """The queries of one trajectory (any world batch; the other envs idle)."""
    return sample_queries(world, cfg, seed, [trajectory_id], stream)


def _sample_chunk(world: World, cfg: Config, seed: int, ids: list[int], stream: str) -> QuerySample:
    from qgmg.sim.world import default_ee

    tree = world.tree
    out = QuerySample(n_trajectories=len(ids))
    plans: list[TrajectoryPlan] = []
    for tid in ids:
        plan = plan_trajectory(tree, cfg, seed, tid, stream)
        if plan is None:
            out.n_no_start += 1
        else:
            plans.append(plan)
    if not plans:
        return out
    b = world.batch
    n_steps = max(p.windows[-1] for p in plans)  # nothing after the last cut-off is needed
    ee = np.tile(default_ee(tree, world.cfg), (b, 1))
    acts = np.zeros((n_steps, b, 3), dtype=np.float32)  # idle envs stand still
    for j, p in enumerate(plans):
        ee[j] = p.start
        acts[:, j] = p.actions[:n_steps]
    wanted = sorted({w for p in plans for w in p.windows})
    world.reset(ee_pos=ee)
    s1 = world.get_state()
    snaps: dict[int, State] = {}
    unstable = np.zeros(b, dtype=bool)
    for t in range(1, n_steps + 1):
        unstable |= world.step(acts[t - 1])
        if t in wanted:
            snaps[t] = world.get_state()
    from qgmg.sim.world import UNSTABLE_REASONS

    reason = world.unstable_reason()
    for j, p in enumerate(plans):
        if unstable[j]:
            out.n_unstable += 1
            name = UNSTABLE_REASONS[int(reason[j])]
            out.unstable_reasons[name] = out.unstable_reasons.get(name, 0) + 1
            continue
        s1_j = s1.select(j)
        for w in p.windows:
            sg_j = snaps[w].select(j)
            if not _moved(s1_j.pos[0], sg_j.pos[0], cfg.plan.delta):
                out.n_still += 1
                continue
            cls, label = query_class(
                s1_j.pos[0], sg_j.pos[0], tree.segment, tree.n_segments, cfg.queries.class_frac
            )
            out.queries.append(
                Query(
                    query_id=query_id(stream, p.trajectory_id, w),
                    trajectory_id=p.trajectory_id,
                    t_window=w,
                    s1=s1_j,
                    sg=sg_j,
                    actions=p.actions[:w].copy(),
                    query_class=cls,
                    label=label,
                    target=p.target,
                    seed=int(seed),
                    split=stream,
                )
            )
    return out


def _moved(s1_pos: np.ndarray, sg_pos: np.ndarray, delta: float) -> bool:
    # Eq. 1's mask must select at least one particle, or the task cost (eq. 2) is 0/0.
    return bool((np.linalg.norm(sg_pos - s1_pos, axis=1) > delta).any())
