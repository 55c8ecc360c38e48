"""The episode viewer: a Rerun recording (and a GIF) of a stored query or evaluation episode.

An evaluation episode (``method`` given) is read from its ``trajectories`` shard: the executed
states, the task cost of each, and, where the shard holds them, the MPPI plan and the resolution
ω of every replan. A stored query (no method) holds only s1, sG and the actions between them, so
its states are replayed from s1 in the simulator (one ``ti.init`` per process, on the CPU).

The recording has one timeline, ``step`` (control steps), and these entities:
``tree/by_segment`` and ``tree/by_resolution`` (every particle, coloured by its segment or by
whether ω holds its segment at full resolution), ``tree/vertices`` (the graph vertices BuildGraph
makes of ω), ``capsule``, ``goal`` (sG, static), ``plan`` (the planned capsule path, logged at
each replan) and ``cost`` (the task cost, eq. 2).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qgmg.errors import QgmgError

# What the viewer draws; display choices, not settings of any computation.
FULL_RGB = (230, 120, 20)  # a segment at full resolution (ω = 1)
COLLAPSED_RGB = (150, 150, 150)  # a collapsed segment (ω = 0)
VERTEX_RGB = (20, 20, 20)
GOAL_RGB = (60, 170, 90)
CAPSULE_RGB = (40, 90, 220)
PLAN_RGB = (220, 30, 30)
POINT_RADIUS_M = 0.006  # particles are a few cm apart
GIF_SIZE_IN = (9.0, 4.6)  # figure size of a GIF frame (inches)
GIF_DPI = 72
GIF_MAX_FRAMES = 200  # longer episodes are subsampled to about this many frames
GIF_MIN_FRAME_MS = 40  # GIF players slow frames shorter than 20 ms down; keep them smooth
_SAFE = re.compile(r"[^A-Za-z0-9._-]")


class ViewError(QgmgError):
    """The run holds no such query or episode, or not what the viewer needs to draw it."""


@dataclass
class Episode:
    """What one view draws: states over time, the goal, the capsule and, if stored, the plans."""

    title: str
    positions: np.ndarray  # (T+1, P, 3) particle positions, s1 first (m)
    ee_pos: np.ndarray  # (T+1, 3) capsule centre (m)
    goal: np.ndarray  # (P, 3) sG's particle positions (m)
    segment: np.ndarray  # (P,) segment of every particle
    omega_at: np.ndarray | None  # (T+1, K) the ω in force at each state, None if none
    vertices_at: list[np.ndarray] | None  # graph vertices (particle indices) at each state
    plan_steps: np.ndarray  # (R,) the step each plan was made at
    plans: np.ndarray  # (R, L, 3) planned capsule displacements (m)
    cost: np.ndarray  # (T+1,) task cost of each state (m)
    radius: float  # capsule radius (m)
    half_length: float  # capsule half length (m)
    axis: np.ndarray  # (3,) capsule axis, a unit vector
    max_action: float  # per-axis clip the world applies to an action (m)
    dt: float  # seconds per control step

    @property
    def steps(self) -> int:
        """Executed control steps (T)."""
        return len(self.positions) - 1

    def plan_path(self, r: int) -> np.ndarray:
        """(L+1, 3): the capsule centres plan ``r`` leads to from where it was made (clipped as
        the world clips each action)."""
        step = int(self.plan_steps[r])
        acts = np.clip(self.plans[r], -self.max_action, self.max_action)
        return self.ee_pos[step] + np.concatenate([np.zeros((1, 3)), np.cumsum(acts, axis=0)])


def episode_name(query_id: str, method: str | None) -> str:
    """A file name stem for a view: the query id and method, other characters as ``_``."""
    return _SAFE.sub("_", f"{query_id}--{method}" if method else query_id)[:120]


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------


def load_episode(run: Any, query_id: str, method: str | None = None, threads: int = 1) -> Episode:
    """The view of query ``query_id`` of ``run``: its evaluation episode with ``method``, or
    with no method the query itself (replayed from s1 on ``threads`` CPU threads)."""
    from qgmg import config
    from qgmg.graph import make_resolution
    from qgmg.sim.capsule import axis_vector
    from qgmg.sim.tree import make_tree

    if not isinstance(query_id, str) or not query_id:
        raise ViewError(f"query id must be a non-empty string, got {query_id!r}")
    try:
        cfg = config.from_dict(run.config, source=run.uri)  # an old run warns once
    except config.ConfigError as e:
        raise ViewError(f"{run.uri}: run.json holds a config this qgmg cannot use ({e})") from None
    query = _load_query(run, query_id)
    tree = make_tree(cfg.tree)
    segment = np.asarray(query.get("segment", tree.segment), np.int64)
    if segment.shape != (query["s1_pos"].shape[0],):
        raise ViewError(
            f"query {query_id!r}: {query['s1_pos'].shape[0]} particles, the run's tree has "
            f"{len(segment)}: the run's tree config does not rebuild its tree"
        )
    if method is None:
        ep = _replay_query(run, cfg, tree, query, threads)
    else:
        ep = _stored_episode(run, cfg, query, method)
    ep.segment = segment
    ep.radius, ep.half_length = cfg.sim.capsule_radius, cfg.sim.capsule_half_length
    ep.axis, ep.max_action, ep.dt = (
        axis_vector(cfg.sim.capsule_axis),
        cfg.sim.max_action,
        cfg.sim.dt,
    )
    if ep.omega_at is not None:
        res = make_resolution(tree, cfg.graph)
        cache: dict[bytes, np.ndarray] = {}
        for om in ep.omega_at:
            cache.setdefault(om.tobytes(), res.vertices(om))
        ep.vertices_at = [cache[om.tobytes()] for om in ep.omega_at]
    return ep


def _load_query(run: Any, query_id: str) -> dict[str, Any]:
    from qgmg.store.errors import StoreError

    try:
        return run.load_query(query_id)
    except StoreError as e:
        if "rows with query_id" in str(e):
            raise ViewError(f"{run.uri}: no query {query_id!r} in the queries table") from None
        raise


def _blank(title: str, query: dict, positions, ee_pos, cost) -> Episode:
    """An Episode of these states; the caller fills in the tree, capsule and plans."""
    return Episode(
        title=title,
        positions=np.asarray(positions, np.float32),
        ee_pos=np.asarray(ee_pos, np.float64),
        goal=np.asarray(query["sg_pos"], np.float32),
        segment=np.zeros(0, np.int64),
        omega_at=None,
        vertices_at=None,
        plan_steps=np.zeros(0, np.int32),
        plans=np.zeros((0, 1, 3), np.float32),
        cost=np.asarray(cost, np.float64),
        radius=0.0,
        half_length=0.0,
        axis=np.zeros(3),
        max_action=0.0,
        dt=0.0,
    )


def _stored_episode(run: Any, cfg: Any, query: dict, method: str) -> Episode:
    """An evaluation episode as its ``trajectories`` shard stored it."""
    import pyarrow.compute as pc

    qid = query["query_id"]
    rows = run.read_table("eval", filters=pc.field("query_id") == qid).to_pylist()
    mine = [r for r in rows if r["method"] == method]
    if not mine:
        have = ", ".join(sorted({r["method"] for r in rows})) or "none"
        raise ViewError(
            f"{run.uri}: no evaluation episode of query {qid!r} with method {method!r} "
            f"(its methods: {have})"
        )
    row = mine[0]
    if row["traj_shard"] is None:
        raise ViewError(f"{run.uri}: the {method!r} episode of {qid!r} stored no trajectory")
    arrays = run.read_arrays("trajectories", row["traj_shard"])
    i = int(row["traj_index"] or 0)
    if not 0 <= i < len(arrays["length"]):
        raise ViewError(
            f"{run.uri}: eval row of {qid!r}/{method} points at row {i} of trajectories shard "
            f"{row['traj_shard']!r}, which holds {len(arrays['length'])}"
        )
    n = int(arrays["length"][i])
    ep = _blank(
        f"{qid} with {method} ({row['episode']})",
        query,
        arrays["pos"][i, : n + 1],
        arrays["ee_pos"][i, : n + 1],
        arrays["cost"][i, : n + 1],
    )
    omega = np.asarray(row["omega"], np.int8)
    if "plans" in arrays:  # stored by this qgmg; older shards hold the executed states only
        r = int(arrays["n_plans"][i])
        ep.plan_steps = arrays["plan_step"][i, :r].astype(np.int32)
        ep.plans = arrays["plans"][i, :r]
        # The ω in force at a state is that of the last plan made at or before it.
        which = np.searchsorted(ep.plan_steps, np.arange(n + 1), side="right") - 1
        ep.omega_at = arrays["plan_omega"][i, :r][np.clip(which, 0, r - 1)]
    else:
        ep.omega_at = np.tile(omega, (n + 1, 1))
    return ep


def _replay_query(run: Any, cfg: Any, tree: Any, query: dict, threads: int) -> Episode:
    """A stored query's states: its actions replayed from s1 in a B=1 world, coloured by the
    query's label ω* where stage 2 made one."""
    import pyarrow.compute as pc

    from qgmg.planning.cost import moved_mask, task_cost
    from qgmg.records import state_from
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.world import World

    init_taichi("cpu", max(1, int(threads)))
    world = World(tree, cfg.sim, batch=1)
    world.set_state(state_from(query, "s1"))
    goal = np.asarray(query["sg_pos"])
    try:
        mask = moved_mask(query["s1_pos"], goal, cfg.plan.delta)
    except ValueError:  # nothing moved: the cost is undefined, show the states all the same
        mask = None
    positions, ee = [query["s1_pos"]], [query["s1_ee_pos"]]
    for a in _progress(query["actions"], f"replaying {query['query_id']}"):
        world.step(np.asarray(a, np.float32)[None])
        state = world.get_state()
        positions.append(state.pos[0].copy())
        ee.append(state.ee_pos[0].copy())
    cost = [task_cost(p, goal, mask) if mask is not None else np.nan for p in positions]
    ep = _blank(f"query {query['query_id']} (its actions replayed)", query, positions, ee, cost)
    qid = query["query_id"]
    if run.rows("stage2"):
        t = run.read_table(
            "stage2", filters=pc.field("query_id") == qid, columns=["omega_star", "feasible"]
        )
        if t.num_rows and t.column("feasible")[0].as_py():
            omega = np.asarray(t.column("omega_star")[0].as_py(), np.int8)
            ep.omega_at = np.tile(omega, (len(positions), 1))
            ep.title += ", coloured by its label ω*"
    return ep


def _progress(items: Any, what: str) -> Any:
    """``items`` with a tqdm bar on a terminal (the library's bars go to stderr)."""
    import sys

    from tqdm.auto import tqdm

    return tqdm(items, desc=what, leave=False, disable=not sys.stderr.isatty())


# --------------------------------------------------------------------------------------------
# drawing
# --------------------------------------------------------------------------------------------


def segment_rgb(k: int) -> np.ndarray:
    """(k, 3) uint8: the segment colours of ``qgmg.sim.viz`` (the report's tree picture)."""
    from qgmg.sim.viz import segment_colors

    return (segment_colors(k)[:, :3] * 255).round().astype(np.uint8)


def resolution_rgb(segment: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """(P, 3) uint8: each particle in the full-resolution or the collapsed colour."""
    full = np.asarray(omega, bool)[segment]
    return np.where(full[:, None], FULL_RGB, COLLAPSED_RGB).astype(np.uint8)


def _z_to(axis: np.ndarray) -> np.ndarray:
    """The quaternion (x, y, z, w) turning +z onto the unit vector ``axis``."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ axis)
    if c < -1 + 1e-9:  # opposite: half a turn about x
        return np.array([1.0, 0.0, 0.0, 0.0])
    q = np.array([*np.cross(z, axis), 1.0 + c])
    return q / np.linalg.norm(q)


def write_rrd(ep: Episode, path: str | Path, recording_id: str | None = None) -> Path:
    """Write the Rerun recording of ``ep`` to ``path`` (see the module docstring for its
    entities); returns the path."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("qgmg", recording_id=recording_id or path.stem)
    rec.save(str(path))
    k = int(ep.segment.max()) + 1 if ep.segment.size else 1
    by_segment = segment_rgb(k)[ep.segment]
    rec.log("goal", rr.Points3D(ep.goal, colors=GOAL_RGB, radii=POINT_RADIUS_M), static=True)
    rec.log("title", rr.TextDocument(ep.title), static=True)
    quat = rr.Quaternion(xyzw=_z_to(ep.axis))
    plan_at = {int(s): r for r, s in enumerate(ep.plan_steps)}
    for t in _progress(range(ep.steps + 1), "recording"):
        rec.set_time("step", sequence=t)
        pos = ep.positions[t]
        rec.log("tree/by_segment", rr.Points3D(pos, colors=by_segment, radii=POINT_RADIUS_M))
        if ep.omega_at is not None:
            rgb = resolution_rgb(ep.segment, ep.omega_at[t])
            rec.log("tree/by_resolution", rr.Points3D(pos, colors=rgb, radii=POINT_RADIUS_M))
            verts = ep.vertices_at[t]
            rec.log(
                "tree/vertices",
                rr.Points3D(pos[verts], colors=VERTEX_RGB, radii=1.6 * POINT_RADIUS_M),
            )
        base = ep.ee_pos[t] - ep.half_length * ep.axis  # Rerun's capsule runs from 0 to +z
        rec.log(
            "capsule",
            rr.Capsules3D(
                lengths=[2 * ep.half_length],
                radii=[ep.radius],
                translations=[base],
                quaternions=[quat],
                colors=[CAPSULE_RGB],
            ),
        )
        if t in plan_at:
            rec.log("plan", rr.LineStrips3D([ep.plan_path(plan_at[t])], colors=[PLAN_RGB]))
        if np.isfinite(ep.cost[t]):
            rec.log("cost", rr.Scalars(float(ep.cost[t])))
    rec.flush()
    rec.disconnect()
    return path


def write_gif(ep: Episode, path: str | Path) -> Path:
    """Write an animated GIF of ``ep`` (front view, x-z: by segment on the left, by resolution
    on the right, the goal in green, the capsule in blue, the current plan in red)."""
    import matplotlib
    from PIL import Image

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    every = max(1, -(-(ep.steps + 1) // GIF_MAX_FRAMES))
    frames_t = list(range(0, ep.steps + 1, every))
    if frames_t[-1] != ep.steps:
        frames_t.append(ep.steps)
    k = int(ep.segment.max()) + 1 if ep.segment.size else 1
    seg_rgb = segment_rgb(k)[ep.segment] / 255.0
    fig, axes = plt.subplots(1, 2, figsize=GIF_SIZE_IN, dpi=GIF_DPI)
    lo = np.minimum(ep.positions.reshape(-1, 3).min(0), ep.ee_pos.min(0)) - 2 * ep.radius
    hi = np.maximum(ep.positions.reshape(-1, 3).max(0), ep.ee_pos.max(0)) + 2 * ep.radius
    artists = []
    for ax, name in zip(axes, ("by segment", "by resolution ω"), strict=True):
        ax.scatter(ep.goal[:, 0], ep.goal[:, 2], s=3, c=[np.array(GOAL_RGB) / 255], alpha=0.35)
        pts = ax.scatter(ep.positions[0, :, 0], ep.positions[0, :, 2], s=4, c=seg_rgb)
        (cap,) = ax.plot([], [], lw=1, color=np.array(CAPSULE_RGB) / 255, solid_capstyle="round")
        (plan,) = ax.plot([], [], lw=1.5, color=np.array(PLAN_RGB) / 255, zorder=5)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[2], hi[2])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_title(name, fontsize=10)
        artists.append((pts, cap, plan))
    title = fig.suptitle(" \n ", fontsize=9)
    fig.tight_layout()
    # The capsule's width in points, so a line with round caps draws it to scale.
    width_pt = _metres_to_points(axes[0], 2 * ep.radius)
    for _pts, cap, _plan in artists:
        cap.set_linewidth(width_pt)
    images = []
    plan_r = -1
    for t in _progress(frames_t, "gif"):
        while plan_r + 1 < len(ep.plan_steps) and ep.plan_steps[plan_r + 1] <= t:
            plan_r += 1
        ends = ep.ee_pos[t] + np.outer([-1, 1], ep.half_length * ep.axis)
        path_xyz = ep.plan_path(plan_r) if plan_r >= 0 else np.zeros((0, 3))
        for i, (pts, cap, plan) in enumerate(artists):
            pts.set_offsets(ep.positions[t][:, [0, 2]])
            if i == 1:
                om = ep.omega_at[t] if ep.omega_at is not None else None
                pts.set_facecolors(
                    resolution_rgb(ep.segment, om) / 255.0 if om is not None else seg_rgb
                )
            cap.set_data(ends[:, 0], ends[:, 2])
            plan.set_data(path_xyz[:, 0], path_xyz[:, 2])
        cost = f"cost {ep.cost[t]:.4f} m" if np.isfinite(ep.cost[t]) else "cost —"
        title.set_text(f"{ep.title}\nstep {t}/{ep.steps}   {cost}")
        fig.canvas.draw()
        images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
    plt.close(fig)
    ms = max(GIF_MIN_FRAME_MS, int(round(1000 * ep.dt * every)))
    images[0].save(path, save_all=True, append_images=images[1:], duration=ms, loop=0)
    return path


def _metres_to_points(ax: Any, metres: float) -> float:
    """How many points ``metres`` along x spans in ``ax`` (for a line drawn to scale)."""
    fig = ax.figure
    fig.canvas.draw()
    x0, x1 = ax.get_xlim()
    width_in = ax.get_window_extent().width / fig.dpi
    return max(1.0, metres / (x1 - x0) * width_in * 72)


def view(
    run: Any,
    query_id: str,
    method: str | None = None,
    *,
    out: str | Path | None = None,
    gif: str | Path | None = None,
    threads: int = 1,
) -> dict[str, str]:
    """Load a query or episode and write its recording to ``out`` and/or its GIF to ``gif``;
    returns what was written, by kind."""
    ep = load_episode(run, query_id, method, threads)
    written = {}
    if out is not None:
        written["rrd"] = str(write_rrd(ep, out, episode_name(query_id, method)))
    if gif is not None:
        written["gif"] = str(write_gif(ep, gif))
    return written
