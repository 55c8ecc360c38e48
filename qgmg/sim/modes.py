"""Measuring the material: the tip trace after a release and its damped-sine fit, a rod's tip
stiffness, and the rods' natural frequencies from their linearised equations.

The release experiment is the one a forester would run on a sapling: push the tip of the longest
main branch sideways with the capsule (about 9 cm), hold it until it is still, take the capsule
away, and record the tip swinging back; the first mode's frequency and damping ratio are those
of the damped sine that best fits the trace. The benchmark, the tests and ``qgmg show-modes`` all
use these functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qgmg.config import SimConfig
from qgmg.sim.tree import Tree


@dataclass(frozen=True)
class DampedSine:
    """x(t) = amplitude exp(-zeta w t) cos(w_d t + phase) + offset, w_d = w sqrt(1 - zeta^2)."""

    freq_hz: float  # damped frequency w_d / (2 pi): what a trace shows
    damping_ratio: float  # zeta
    amplitude: float
    phase: float
    offset: float
    rms: float  # root mean square of the fit's residual (same unit as x)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """The fitted curve at times ``t``."""
        wd = 2 * np.pi * self.freq_hz
        sigma = self.damping_ratio * wd / np.sqrt(max(1.0 - self.damping_ratio**2, 1e-12))
        return self.amplitude * np.exp(-sigma * t) * np.cos(wd * t + self.phase) + self.offset


def _model(p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Curve and Jacobian of (amplitude, sigma, w_d, phase, offset) at times t."""
    a, sigma, wd, ph, c = p
    env = np.exp(-sigma * t)
    cos, sin = np.cos(wd * t + ph), np.sin(wd * t + ph)
    y = a * env * cos + c
    jac = np.stack(
        [env * cos, -t * a * env * cos, -t * a * env * sin, -a * env * sin, np.ones_like(t)], 1
    )
    return y, jac


def fit_damped_sine(t: np.ndarray, x: np.ndarray) -> DampedSine:
    """The damped sine closest to the trace ``x`` at times ``t`` (least squares, Levenberg-
    Marquardt from a zero-crossing and log-decrement guess). ValueError if the trace does not
    oscillate (fewer than two zero crossings about its final value)."""
    t = np.asarray(t, np.float64)
    x = np.asarray(x, np.float64)
    if t.ndim != 1 or t.shape != x.shape or len(t) < 8:
        raise ValueError(
            f"fit_damped_sine needs two equal 1-d arrays of >= 8 samples, got {x.shape}"
        )
    if not (np.isfinite(t).all() and np.isfinite(x).all()):
        raise ValueError("fit_damped_sine: the trace has NaN or inf")
    c0 = float(np.median(x[-max(len(x) // 4, 2) :]))
    y = x - c0
    cross = np.flatnonzero(np.sign(y[1:]) * np.sign(y[:-1]) < 0)
    if len(cross) < 2:
        raise ValueError("fit_damped_sine: the trace does not oscillate (under two zero crossings)")
    tc = t[cross] - y[cross] * (t[cross + 1] - t[cross]) / (y[cross + 1] - y[cross])
    half = float(np.median(np.diff(tc)))
    wd0 = np.pi / half
    peaks = [np.abs(y[a:b]).max() for a, b in zip(cross[:-1], cross[1:], strict=True)]
    sigma0 = 0.0
    if len(peaks) >= 2 and peaks[0] > 0 and peaks[-1] > 0:
        sigma0 = max(np.log(peaks[0] / peaks[-1]) / (half * (len(peaks) - 1)), 0.0)
    a0 = float(y[0]) if abs(y[0]) > 0 else float(np.abs(y).max())
    p = np.array([a0, sigma0, wd0, 0.0, c0])
    mu = 1e-3
    y_fit, jac = _model(p, t)
    cost = float(np.sum((x - y_fit) ** 2))
    for _ in range(200):
        r = x - y_fit
        jtj = jac.T @ jac
        step = np.linalg.solve(jtj + mu * np.diag(np.diag(jtj) + 1e-12), jac.T @ r)
        trial = p + step
        trial[1] = max(trial[1], 0.0)
        y_new, jac_new = _model(trial, t)
        new_cost = float(np.sum((x - y_new) ** 2))
        if new_cost < cost:
            done = cost - new_cost < 1e-12 * max(cost, 1e-30)
            p, y_fit, jac, cost = trial, y_new, jac_new, new_cost
            mu = max(mu / 3, 1e-12)
            if done:
                break
        else:
            mu *= 4
            if mu > 1e12:
                break
    a, sigma, wd, ph, c = p
    if a < 0:
        a, ph = -a, ph + np.pi
    wd = abs(wd)
    zeta = sigma / np.sqrt(sigma**2 + wd**2)
    ph = float((ph + np.pi) % (2 * np.pi) - np.pi)
    rms = float(np.sqrt(cost / len(t)))
    return DampedSine(float(wd / (2 * np.pi)), float(zeta), float(a), ph, float(c), rms)


# --------------------------------------------------------------------------------------------
# the release experiment
# --------------------------------------------------------------------------------------------


def longest_main_branch_tip(tree: Tree) -> int:
    """The particle farthest along the longest branch that forks off the trunk."""
    main = np.unique(tree.branch[tree.depth == 1])
    if len(main) == 0:
        raise ValueError("the tree has no branch off the trunk")
    # every branch is sampled at one spacing: its slice count is its length
    length = [len(np.unique(tree.slice_of[tree.branch == b])) for b in main]
    on = np.flatnonzero(tree.branch == main[int(np.argmax(length))])
    return int(on[np.argmax(tree.reach[on])])


@dataclass
class Release:
    """A release experiment's record."""

    time: np.ndarray  # (T,) seconds since the release
    trace: np.ndarray  # (T,) tip displacement from rest along its displacement at release (m)
    fit: DampedSine
    particle: int  # the tip
    pushed: float  # tip displacement at release (m)
    residual: float  # largest particle distance from rest at the end (m)
    unstable: bool


def release(
    tree: Tree,
    cfg: SimConfig,
    particle: int | None = None,
    push: float = 0.09,
    speed: float = 0.3,
    hold_s: float = 1.5,
    record_s: float = 4.0,
) -> Release:
    """Push ``particle`` (default the longest main branch's tip) ``push`` metres across its
    branch at ``speed`` times the action bound, hold for ``hold_s``, take the capsule away and
    record ``record_s`` of the tip swinging (one B=1 world of ``cfg``)."""
    from qgmg.sim.world import World, approach

    if particle is None:
        particle = longest_main_branch_tip(tree)
    gap = 0.01
    start, d = approach(tree, cfg, particle, gap=gap)
    world = World(tree, cfg, batch=1)
    world.reset(start[None])
    step = speed * cfg.max_action
    n_push = int(np.ceil((gap + push) / step))
    act = (d * step).astype(np.float32)[None]
    for _ in range(n_push):
        world.step(act)
    zero = np.zeros((1, 3), np.float32)
    for _ in range(int(round(hold_s / cfg.dt))):
        world.step(zero)
    state = world.get_state()
    rest = tree.rest[particle].astype(np.float64)
    disp0 = state.pos[0, particle] - rest
    pushed = float(np.linalg.norm(disp0))
    if pushed < 1e-4:
        raise ValueError(f"release: the capsule did not move particle {particle}")
    away = state.ee_pos.copy()
    away[0, 2] += 100.0  # the capsule leaves at once, far from the tree
    state.ee_pos = away
    world.set_state(state)
    n = int(round(record_s / cfg.dt))
    trace = np.empty(n + 1)
    trace[0] = pushed
    u = disp0 / pushed
    for k in range(n):
        world.step(zero)
        trace[k + 1] = float((world.get_state().pos[0, particle] - rest) @ u)
    end = world.get_state().pos[0]
    t = np.arange(n + 1) * cfg.dt
    return Release(
        time=t,
        trace=trace,
        fit=fit_damped_sine(t, trace),
        particle=int(particle),
        pushed=pushed,
        residual=float(np.linalg.norm(end - tree.rest, axis=1).max()),
        unstable=bool(world.unstable()[0]),
    )


def tip_stiffness(
    rod: Tree, cfg: SimConfig, push: float = 0.02, steps: int = 20, hold_s: float = 4.0
) -> float:
    """Static tip stiffness (N/m) of a vertical rod (``qgmg.sim.tree.make_rod``): the capsule
    pushes its tip ``push`` metres sideways over ``steps`` steps and holds; the force it feels,
    averaged over the last half second, over the tip's displacement."""
    from qgmg.sim.world import World, approach

    tip = int(np.argmax(rod.rest[:, 2]))
    start, d = approach(rod, cfg, tip, gap=0.0)
    world = World(rod, cfg, batch=1)
    world.reset(start[None])
    act = (d * push / steps).astype(np.float32)[None]
    for _ in range(steps):
        world.step(act)
    zero = np.zeros((1, 3), np.float32)
    n_hold = int(round(hold_s / cfg.dt))
    last = max(1, int(round(0.5 / cfg.dt)))
    force, moved = [], []
    top = rod.slice_of == rod.slice_of[tip]
    for k in range(n_hold):
        world.step(zero)
        if k >= n_hold - last:
            force.append(world.contact_force()[0] @ d)
            centre = world.get_state().pos[0, top].mean(0) - rod.rest[top].mean(0)
            moved.append(centre @ d)
    if world.unstable()[0]:
        raise ValueError("tip_stiffness: the rod went unstable")
    return float(np.mean(force) / np.mean(moved))


# --------------------------------------------------------------------------------------------
# modal analysis
# --------------------------------------------------------------------------------------------


def natural_frequencies(tree: Tree, cfg: SimConfig, n: int = 6) -> np.ndarray:
    """The lowest ``n`` undamped natural frequencies (Hz) of the rods linearised at rest, without
    gravity's change under rotation: what a release should show, up to damping and gravity."""
    from qgmg.sim.layout import build_layout, rest_matrices

    lay = build_layout(tree, cfg)
    k, m = rest_matrices(lay)
    f = lay.n_free
    # M is block diagonal: K -> L^-1 K L^-T block by block (L the blocks' Cholesky factors)
    blocks = m.reshape(f, 6, f, 6)[np.arange(f), :, np.arange(f), :]
    li = np.linalg.inv(np.linalg.cholesky(blocks))
    k4 = k.reshape(f, 6, f, 6)
    sym = np.einsum("aij,ajbk,blk->aibl", li, k4, li, optimize=True).reshape(6 * f, 6 * f)
    w2 = np.linalg.eigvalsh(0.5 * (sym + sym.T))
    return np.sqrt(np.maximum(w2[:n], 0.0)) / (2 * np.pi)
