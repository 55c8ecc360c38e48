"""Pictures of the tree and the world (matplotlib, Agg): segments, a push and its release, and
the tip trace of a release with its fitted first mode (to check a material against)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qgmg.config import SimConfig
from qgmg.sim.tree import Tree

_VIEWS = {"front (x-z)": (0, 2), "side (y-z)": (1, 2)}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def segment_colors(k: int) -> np.ndarray:
    """(k, 4) RGBA: distinct colours for k segments."""
    plt = _plt()
    cmap = plt.get_cmap("tab10" if k <= 10 else "tab20")
    return np.array([cmap(i % cmap.N) for i in range(k)])


def _label(ax, x: float, y: float, text: str) -> None:
    import matplotlib.patheffects as pe

    ax.text(
        x,
        y,
        text,
        ha="center",
        va="center",
        fontsize=11,
        fontweight="bold",
        path_effects=[pe.withStroke(linewidth=3, foreground="white")],
    )


def plot_tree(tree: Tree, path: str | Path, title: str | None = None) -> Path:
    """Front and side views of the tree coloured by segment, with segment ids at centroids."""
    plt = _plt()
    colors = segment_colors(tree.n_segments)
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 7), constrained_layout=True)
    size = 4 + 600 * tree.radius**2 / max(float(tree.radius.max()) ** 2, 1e-12)
    for ax, (name, (i, j)) in zip(axes, _VIEWS.items(), strict=True):
        order = np.argsort(tree.rest[:, 1 - i])  # far particles first
        ax.scatter(
            tree.rest[order, i],
            tree.rest[order, j],
            s=size[order],
            c=colors[tree.segment[order]],
            edgecolors="none",
        )
        pins = tree.pinned
        ax.scatter(tree.rest[pins, i], tree.rest[pins, j], s=14, marker="s", c="k", label="pinned")
        for k in range(tree.n_segments):
            c = tree.rest[tree.segment == k].mean(0)
            _label(ax, c[i], c[j], str(k))
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("z (m)")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    handles = [
        plt.Line2D([], [], ls="", marker="o", color=colors[k], label=f"{k}: {n}")
        for k, n in enumerate(tree.segment_names)
    ]
    axes[1].legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=9)
    fig.suptitle(
        title
        or f"tree seed {tree.seed}: {tree.n_particles} particles, {tree.n_segments} segments, "
        f"spacing {tree.spacing * 100:.1f} cm"
    )
    return save_figure(fig, path)


@dataclass
class PushRun:
    """Frames of a push: particle positions and capsule centres at chosen control steps."""

    pos: list[np.ndarray]  # per frame (P, 3)
    ee: list[np.ndarray]  # per frame (3,)
    labels: list[str]
    particle: int  # the pushed particle
    max_disp: float  # largest displacement of the pushed particle (m)
    residual: float  # largest particle distance from rest at the end (m)
    unstable: bool


def run_push(
    tree: Tree,
    cfg: SimConfig,
    segment: str = "branch0.tip",
    push_steps: int = 8,
    settle_steps: int = 60,
) -> PushRun:
    """Push the tip of ``segment`` for ``push_steps``, pull back, and let the branch settle."""
    from qgmg.sim.world import World, approach

    if segment not in tree.segment_names:
        raise ValueError(f"segment {segment!r} not in this tree; it has {tree.segment_names}")
    idx = np.flatnonzero(tree.segment == tree.segment_names.index(segment))
    tip = int(idx[np.argmax(tree.reach[idx])])
    start, d = approach(tree, cfg, tip)
    world = World(tree, cfg, batch=1)
    world.reset(start[None])
    push = (d * cfg.max_action)[None]
    frames, ees, labels, disp = [], [], [], []

    def grab(label: str) -> None:
        s = world.get_state()
        frames.append(s.pos[0])
        ees.append(s.ee_pos[0])
        labels.append(label)

    def track() -> None:
        disp.append(float(np.linalg.norm(world.get_state().pos[0, tip] - tree.rest[tip])))

    grab("rest")
    for k in range(push_steps):
        world.step(push)
        track()
        if k == push_steps // 2 - 1:
            grab(f"pushing, step {k + 1}")
    grab(f"pushed, step {push_steps}")
    for _ in range(push_steps):
        world.step(-push)
        track()
    t = 2 * push_steps
    grab(f"released, step {t}")
    marks = {settle_steps // 6: "springing back", settle_steps - 1: "settled"}
    for k in range(settle_steps):
        world.step(np.zeros((1, 3)))
        track()
        if k in marks:
            grab(f"{marks[k]}, step {t + k + 1}")
    end = world.get_state().pos[0]
    return PushRun(
        frames,
        ees,
        labels,
        tip,
        max(disp),
        float(np.linalg.norm(end - tree.rest, axis=1).max()),
        bool(world.unstable()[0]),
    )


def plot_push(tree: Tree, cfg: SimConfig, run: PushRun, path: str | Path) -> Path:
    """A strip of frames viewed along the capsule axis: rest pose in grey, the tree coloured by
    segment, the capsule as a disc, the pushed particle circled."""
    plt = _plt()
    from matplotlib.patches import Circle, Rectangle

    axis = "xyz".index(cfg.capsule_axis)
    i, j = [a for a in range(3) if a != axis][:2] if axis != 2 else (0, 1)
    colors = segment_colors(tree.n_segments)
    p = tree.rest[run.particle]
    span = max(0.35, 2.5 * run.max_disp)
    lo = np.array([p[i] - span, p[j] - span])
    n = len(run.pos)
    fig, axes = plt.subplots(1, n, figsize=(3.1 * n, 3.6), constrained_layout=True)
    for ax, pos, ee, label in zip(np.atleast_1d(axes), run.pos, run.ee, run.labels, strict=True):
        ax.scatter(tree.rest[:, i], tree.rest[:, j], s=5, c="0.82", edgecolors="none")
        ax.scatter(pos[:, i], pos[:, j], s=7, c=colors[tree.segment], edgecolors="none")
        ax.scatter(
            [pos[run.particle, i]],
            [pos[run.particle, j]],
            s=60,
            facecolors="none",
            edgecolors="k",
            linewidths=1.2,
        )
        if axis != 2:
            ax.add_patch(Circle((ee[i], ee[j]), cfg.capsule_radius, color="tab:red", alpha=0.6))
        else:
            hl, r = cfg.capsule_half_length, cfg.capsule_radius
            ax.add_patch(
                Rectangle((ee[i] - r, ee[j] - r), 2 * r, 2 * r + 2 * hl, alpha=0.6, color="tab:red")
            )
        d = np.linalg.norm(pos[run.particle] - p)
        ax.set_title(f"{label}\ntip moved {100 * d:.1f} cm", fontsize=9)
        ax.set_xlim(lo[0], lo[0] + 2 * span)
        ax.set_ylim(lo[1], lo[1] + 2 * span)
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i] + " (m)", fontsize=8)
        ax.tick_params(labelsize=7)
    np.atleast_1d(axes)[0].set_ylabel("xyz"[j] + " (m)", fontsize=8)
    fig.suptitle(
        f"capsule pushes {tree.segment_names[tree.segment[run.particle]]} "
        f"(max {100 * run.max_disp:.1f} cm), released, springs back "
        f"(residual {1000 * run.residual:.2f} mm){', UNSTABLE' if run.unstable else ''}",
        fontsize=10,
    )
    return save_figure(fig, path)


@dataclass
class ModesPlot:
    """What ``plot_modes`` drew, read back from the figure's artists."""

    path: Path
    trace: np.ndarray  # (T, 2) time (s), tip displacement (mm) of the plotted trace
    fit: np.ndarray  # (T', 2) the plotted fitted curve (s, mm)
    title: str


def plot_modes(run, path: str | Path, title: str | None = None) -> ModesPlot:
    """The tip trace of a release (``qgmg.sim.modes.Release``) in mm against time, its fitted
    damped sine and envelope, and the fit's frequency and damping ratio in the title."""
    plt = _plt()
    fit = run.fit
    t = np.asarray(run.time, np.float64)
    fine = np.linspace(t[0], t[-1], 400)
    fig, ax = plt.subplots(figsize=(8.5, 4.2), constrained_layout=True)
    (trace_line,) = ax.plot(
        t, 1e3 * run.trace, "o", ms=3, color="tab:blue", label="tip (simulated)"
    )
    (fit_line,) = ax.plot(fine, 1e3 * fit(fine), "-", color="tab:red", lw=1.2, label="damped sine")
    wd = 2 * np.pi * fit.freq_hz
    sigma = fit.damping_ratio * wd / np.sqrt(max(1.0 - fit.damping_ratio**2, 1e-12))
    env = fit.amplitude * np.exp(-sigma * fine)
    for sign in (1, -1):
        ax.plot(fine, 1e3 * (fit.offset + sign * env), ":", color="tab:red", lw=0.8)
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel("time since release (s)")
    ax.set_ylabel("tip displacement along the push (mm)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=9)
    text = title or (
        f"release of particle {run.particle} from {1e3 * run.pushed:.0f} mm: "
        f"f = {fit.freq_hz:.3f} Hz, damping ratio {fit.damping_ratio:.3f}, "
        f"residual {1e3 * run.residual:.2f} mm{', UNSTABLE' if run.unstable else ''}"
    )
    ax.set_title(text, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=110)
    drawn = ModesPlot(path, trace_line.get_xydata(), fit_line.get_xydata(), ax.get_title())
    plt.close(fig)
    return drawn


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` and close it; the path written."""
    path = Path(path)
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path
