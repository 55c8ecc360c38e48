"""The episode picture: start, goal and reached tree, the end-effector path, cost over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qgmg.planning.episode import EpisodeResult

_START, _GOAL, _REACHED, _PATH = "#8c8c8c", "#2ca02c", "#d62728", "#1f77b4"
_MARGIN = 0.08  # metres of context around the moved particles and the capsule path


def capsule_outline(centre: np.ndarray, axis: np.ndarray, half_length: float, radius: float):
    """(N, 2) outline of a capsule projected onto a plane: centre (2,), in-plane axis part (2,)."""
    ang = np.linspace(0.0, np.pi, 32)
    length = float(np.linalg.norm(axis))
    if length * half_length < 1e-9:  # axis normal to the view: a circle
        full = np.linspace(0.0, 2 * np.pi, 64)
        return centre + radius * np.stack([np.cos(full), np.sin(full)], 1)
    u = axis / length
    n = np.array([-u[1], u[0]])
    a, b = centre + half_length * length * u, centre - half_length * length * u
    # Half circle around each end, swept from +n over the end to -n.
    cap_a = a + radius * (np.outer(np.cos(ang), n) + np.outer(np.sin(ang), u))
    cap_b = b + radius * (np.outer(np.cos(ang), -n) - np.outer(np.sin(ang), u))
    return np.concatenate([cap_a, cap_b, cap_a[:1]])


def _view(ax, result, goal_pos, moved, h: int, capsule) -> None:
    start, reached, path = result.positions[0], result.positions[-1], result.ee_path
    still = ~moved
    ax.scatter(start[still, h], start[still, 2], s=3, c=_START, alpha=0.25, lw=0)
    ax.scatter(
        start[moved, h],
        start[moved, 2],
        s=14,
        facecolors="none",
        edgecolors=_START,
        lw=0.7,
        label="start $s_1$ (moved points)",
    )
    ax.scatter(goal_pos[moved, h], goal_pos[moved, 2], s=9, c=_GOAL, lw=0, label="goal $s_G$")
    ax.scatter(
        reached[moved, h],
        reached[moved, 2],
        s=12,
        c=_REACHED,
        marker="x",
        lw=0.8,
        label="reached $s_T$",
    )
    ax.plot(path[:, h], path[:, 2], "-", c=_PATH, lw=1.8, label="end-effector path")
    ax.plot(path[0, h], path[0, 2], "o", c=_PATH, ms=4, mfc="white")
    ax.plot(path[-1, h], path[-1, 2], "o", c=_PATH, ms=4)
    if capsule is not None:
        axis, half, radius = capsule
        for centre, style in ((path[0], ":"), (path[-1], "-")):
            o = capsule_outline(centre[[h, 2]], np.asarray(axis)[[h, 2]], half, radius)
            ax.plot(o[:, 0], o[:, 1], style, c=_PATH, lw=1.0, alpha=0.8)
    # Zoom onto what moved: a push is centimetres on a tree of metres.
    pts = np.concatenate([start[moved], goal_pos[moved], reached[moved], path])[:, [h, 2]]
    lo, hi = pts.min(0) - _MARGIN, pts.max(0) + _MARGIN
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{'xyz'[h]} (m)")
    ax.set_ylabel("z (m)")
    ax.grid(alpha=0.3)


def episode_figure(
    result: EpisodeResult,
    goal_pos: np.ndarray,
    moved: np.ndarray,
    *,
    replan_every: int,
    capsule: tuple[np.ndarray, float, float] | None = None,
    title: str = "",
):
    """The episode picture as a matplotlib Figure (no pyplot state): front (x-z) and side (y-z)
    views zoomed on the moved particles, with the capsule (axis (3,), half length, radius) at
    start (dotted) and end, and the task cost over time with the replans marked."""
    from matplotlib.figure import Figure

    goal_pos = np.asarray(goal_pos)
    moved = np.asarray(moved, dtype=bool)
    if goal_pos.shape != result.positions.shape[1:] or moved.shape != (goal_pos.shape[0],):
        raise ValueError(
            f"draw_episode: goal_pos must be {result.positions.shape[1:]} and moved "
            f"({result.positions.shape[1]},), got {goal_pos.shape} and {moved.shape}"
        )
    fig = Figure(figsize=(16, 5.6))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1, 1.1]})
    for ax, h, name in ((axes[0], 0, "front view (x-z)"), (axes[1], 1, "side view (y-z)")):
        _view(ax, result, goal_pos, moved, h, capsule)
        ax.set_title(f"{name}, {int(moved.sum())} moved particles")
    axes[0].legend(loc="best", fontsize=8, framealpha=0.85)

    ax = axes[2]
    steps = np.arange(len(result.cost_per_step))
    ax.plot(steps, result.cost_per_step * 100, "-o", ms=3, c=_REACHED, label="MPC, eq. 2")
    ax.axhline(result.nothing_cost * 100, ls="--", c=_START, label="doing nothing")
    for t in range(0, len(steps) - 1, replan_every):
        ax.axvline(t, c=_PATH, alpha=0.15, lw=1)
    ax.set_xlabel("control step (faint lines: replans)")
    ax.set_ylabel("task cost: mean distance of moved particles to goal (cm)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(
        f"final {result.final_cost * 100:.2f} cm vs doing nothing "
        f"{result.nothing_cost * 100:.2f} cm\nplanning {result.planning_s:.1f} s, "
        f"{result.n_replans} replans, {result.mppi_iterations} MPPI iterations"
    )
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def draw_episode(
    result: EpisodeResult,
    goal_pos: np.ndarray,
    moved: np.ndarray,
    out: str | Path,
    *,
    replan_every: int,
    capsule: tuple[np.ndarray, float, float] | None = None,
    title: str = "",
) -> Path:
    """Write ``episode_figure`` as a PNG at ``out``; returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = episode_figure(
        result, goal_pos, moved, replan_every=replan_every, capsule=capsule, title=title
    )
    FigureCanvasAgg(fig)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out
