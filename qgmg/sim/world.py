"""The Taichi world: B elastic trees and B kinematic capsules, stepped together.

Physics (position-based, FleX-style cluster shape matching; layout in ``qgmg.sim.layout``). At the
start of a control step every cluster's rotation is fitted from scratch (polar factor of its
moment matrix A by scaled Newton iteration), so no solver state outlives a step and
``set_state(get_state())`` continues exactly. Then, per substep of ``h = dt / substeps``:

1. predict: ``v += h (g - R_home g)``, damp, ``x += h v``. The rest pose carries a prestress that
   balances gravity in the material frame (``R_home`` is the rotation of the particle's home
   cluster), so the rest pose is exactly an equilibrium and the tree does not sag; a bent branch
   feels the change of gravity's direction relative to it.
2. ``solver_iterations`` Jacobi sweeps: every cluster tracks its best rotation (warm-started
   rotation extraction, Mueller et al. 2016) and centroid; every free particle moves toward the
   mean of its clusters' goal positions by its stiffness, then is projected out of the capsule
   along the surface normal. Larger clusters on the trunk make it stiffer than the twigs.
3. ``v = (x - x_prev) / h``; pinned particles never move.

Everything is computed in displacements from rest, so the rest pose is reproduced bit for bit.

The capsule moves linearly across the substeps of a control step. It only pushes: the projection
is along the normal, with no friction, so nothing is ever dragged along.

Each env runs its substeps serially inside one parallel-over-envs kernel launch per control step:
no atomics, no races, so results are bit-identical for any thread count and batch composition.
An env is flagged unstable (sticky until reset/set_state) on NaN/inf, a particle faster than
``unstable_speed`` in any substep, or an edge strained past ``unstable_strain`` after a step.
"""

import math

import numpy as np
import taichi as ti

from qgmg.config import SimConfig
from qgmg.sim.capsule import AXES, axis_vector, capsule_distance
from qgmg.sim.layout import Layout, build_layout
from qgmg.sim.state import State
from qgmg.sim.tree import Tree


@ti.func
def _quat_mul(a, b):
    return ti.Vector(
        [
            a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
        ]
    )


@ti.func
def _quat_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ti.Matrix(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@ti.func
def _col(m, j):
    return ti.Vector([m[0, j], m[1, j], m[2, j]])


@ti.func
def _nonfinite(v) -> ti.i32:
    """1 if any component is NaN or inf, tested on the exponent bits (fast-math drops NaN
    comparisons)."""
    bad = 0
    for j in ti.static(range(3)):
        if ti.bit_cast(v[j], ti.u32) & ti.u32(0x7F800000) == ti.u32(0x7F800000):
            bad = 1
    return bad


@ti.func
def _rotation_step(q, a):
    """One step of Mueller et al.'s rotation extraction: rotate q toward the polar part of a."""
    r = _quat_mat(q)
    num = ti.Vector([0.0, 0.0, 0.0])
    den = 0.0
    for j in ti.static(range(3)):
        num += _col(r, j).cross(_col(a, j))
        den += _col(r, j).dot(_col(a, j))
    omega = num / (ti.abs(den) + 1e-9)
    ang = omega.norm()
    out = q
    if ang > 1e-9:
        s = ti.sin(0.5 * ang) / ang
        dq = ti.Vector([ti.cos(0.5 * ang), s * omega[0], s * omega[1], s * omega[2]])
        out = _quat_mul(dq, q).normalized()
    return out


@ti.func
def _polar(a, iters):
    """Orthogonal polar factor of a by scaled Newton iteration (Higham); identity when a is
    singular or inverted (det <= 0), where no rotation fits."""
    x = ti.Matrix.identity(ti.f32, 3)
    if a.determinant() > 1e-30:
        x = a
        for _ in range(iters):
            y = x.inverse().transpose()
            g = ti.sqrt(ti.sqrt(y.norm_sqr() / x.norm_sqr()))
            x = 0.5 * (g * x + y / g)
    return x


@ti.func
def _mat_quat(m):
    """Rotation matrix -> unit quaternion (w, x, y, z), Shepperd's branch for stability."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    q = ti.Vector([1.0, 0.0, 0.0, 0.0])
    if tr > 0:
        s = 2.0 * ti.sqrt(tr + 1.0)
        q = ti.Vector(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * ti.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = ti.Vector(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * ti.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ti.Vector(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = 2.0 * ti.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ti.Vector(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    return q.normalized()


def default_ee(tree: Tree, cfg: SimConfig) -> np.ndarray:
    """A capsule centre clear of the tree: beside it (-y, or -x for a y axis) at 60% height."""
    rest = tree.rest.astype(np.float64)
    z = 0.6 * rest[:, 2].max()
    side = 0 if cfg.capsule_axis == "y" else 1
    pos = np.zeros(3)
    pos[side] = rest[:, side].min() - cfg.capsule_radius - cfg.capsule_clearance
    pos[2] = z
    return pos.astype(np.float32)


@ti.data_oriented
class World:
    """B independent trees with capsule end-effectors; see the module docstring for the physics."""

    def __init__(self, tree: Tree, cfg: SimConfig, batch: int):
        """B = ``batch`` copies of ``tree`` at rest. Taichi must be initialised by the caller
        (``qgmg.sim.runtime.init_taichi``); if it is not, it is initialised from ``cfg``."""
        if not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ValueError(f"World batch must be an integer >= 1, got {batch!r}")
        from qgmg.sim import runtime

        if runtime._initialised is None:
            runtime.init_taichi(cfg.arch, cfg.threads)
        self.tree = tree
        self.cfg = cfg
        self.batch = int(batch)
        self.n_particles = tree.n_particles
        self.history = int(cfg.velocity_history)
        self.layout: Layout = build_layout(tree, cfg)
        lay = self.layout
        b, p, c, h = self.batch, self.n_particles, lay.n_clusters, self.history
        self._p, self._c, self._e = p, c, len(lay.edges)
        sub_dt = cfg.dt / cfg.substeps
        self._h = float(sub_dt)
        self._damp = float(math.exp(-cfg.damping * sub_dt))
        self._axis = AXES[cfg.capsule_axis]
        self._normal = AXES["x" if cfg.capsule_axis == "z" else "z"]
        self._pad = max(1, -(-cfg.parallel_items // self.batch))

        # dynamic per-env state
        self.x = ti.Vector.field(3, ti.f32, shape=(b, p))
        self.v = ti.Vector.field(3, ti.f32, shape=(b, p))
        self.x_prev = ti.Vector.field(3, ti.f32, shape=(b, p))
        self.x_start = ti.Vector.field(3, ti.f32, shape=(b, p))
        self.vel_hist = ti.Vector.field(3, ti.f32, shape=(b, p, h))
        self.ee = ti.Vector.field(3, ti.f32, shape=b)
        self.ee_hist = ti.Vector.field(3, ti.f32, shape=(b, h))
        self.rot = ti.Vector.field(4, ti.f32, shape=(b, c))
        self.rmat = ti.Matrix.field(3, 3, ti.f32, shape=(b, c))
        self.cen = ti.Vector.field(3, ti.f32, shape=(b, c))
        self.acc_c = ti.Vector.field(3, ti.f32, shape=(b, c))  # moment accumulators
        self.acc_a = ti.Matrix.field(3, 3, ti.f32, shape=(b, c))
        self.flag = ti.field(ti.i32, shape=b)
        # static layout
        self.rest = ti.Vector.field(3, ti.f32, shape=p)
        self.free = ti.field(ti.i32, shape=p)
        self.stiff = ti.field(ti.f32, shape=p)
        self.inv_count = ti.field(ti.f32, shape=p)
        self.home = ti.field(ti.i32, shape=p)
        self.cl_s = ti.Matrix.field(3, 3, ti.f32, shape=c)
        self.pm_ptr = ti.field(ti.i32, shape=p + 1)
        self.pm_cl = ti.field(ti.i32, shape=len(lay.pm_cl))
        self.pm_q = ti.Vector.field(3, ti.f32, shape=len(lay.pm_cl))
        self.pm_w = ti.field(ti.f32, shape=len(lay.pm_cl))
        self.edge = ti.Vector.field(2, ti.i32, shape=max(self._e, 1))
        self.rest_len = ti.field(ti.f32, shape=max(self._e, 1))

        self.rest.from_numpy(lay.rest)
        self.free.from_numpy((~lay.pinned).astype(np.int32))
        self.stiff.from_numpy(lay.stiff)
        self.inv_count.from_numpy((1.0 / np.diff(lay.pm_ptr)).astype(np.float32))
        self.home.from_numpy(lay.home)
        self.cl_s.from_numpy(lay.cl_s)
        self.pm_ptr.from_numpy(lay.pm_ptr)
        self.pm_cl.from_numpy(lay.pm_cl)
        self.pm_q.from_numpy(lay.pm_q)
        self.pm_w.from_numpy(lay.pm_w)
        if self._e:
            self.edge.from_numpy(lay.edges)
            self.rest_len.from_numpy(lay.rest_len)
        self._default_ee = default_ee(tree, cfg)
        self.reset()

    # ----------------------------------------------------------------------------------------
    # public API
    # ----------------------------------------------------------------------------------------

    def reset(self, ee_pos: np.ndarray | None = None) -> None:
        """All envs to the rest pose at rest; capsules at ``ee_pos`` (B,3) or clear of the tree."""
        if ee_pos is None:
            ee = np.tile(self._default_ee, (self.batch, 1))
        else:
            ee = self._check_array("ee_pos", ee_pos, (self.batch, 3))
        b, p, h = self.batch, self.n_particles, self.history
        pos = np.broadcast_to(self.layout.rest, (b, p, 3))
        zeros = np.zeros((b, p, 3), np.float32)
        self.set_state(State(pos, zeros, ee, np.zeros((b, h, 3)), np.zeros((b, p, h, 3))))

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Advance every env one control step by capsule displacements ``actions`` (B,3), clipped
        per axis to ``max_action``; returns the (sticky) unstable flags (B,) bool."""
        a = self._check_array("actions", actions, (self.batch, 3))
        a = np.clip(a, -self.cfg.max_action, self.cfg.max_action).astype(np.float32)
        self._step_kernel(np.ascontiguousarray(a))
        return self.unstable()

    def get_state(self) -> State:
        """A copy of every env's state."""
        return State(
            pos=self.x.to_numpy(),
            vel=self.v.to_numpy(),
            ee_pos=self.ee.to_numpy(),
            ee_hist=self.ee_hist.to_numpy(),
            vel_hist=self.vel_hist.to_numpy(),
        )

    def set_state(self, state: State) -> None:
        """Load ``state`` (batch must equal the world's); clears the unstable flags."""
        if not isinstance(state, State):
            raise ValueError(f"set_state expects a State, got {type(state).__name__}")
        b, p, h = self.batch, self.n_particles, self.history
        self._check_array("state.pos", state.pos, (b, p, 3), finite=False)
        self._check_array("state.vel", state.vel, (b, p, 3), finite=False)
        self._check_array("state.ee_pos", state.ee_pos, (b, 3))
        self._check_array("state.ee_hist", state.ee_hist, (b, h, 3))
        self._check_array("state.vel_hist", state.vel_hist, (b, p, h, 3), finite=False)
        self.x.from_numpy(np.ascontiguousarray(state.pos, dtype=np.float32))
        self.v.from_numpy(np.ascontiguousarray(state.vel, dtype=np.float32))
        self.ee.from_numpy(np.ascontiguousarray(state.ee_pos, dtype=np.float32))
        self.ee_hist.from_numpy(np.ascontiguousarray(state.ee_hist, dtype=np.float32))
        self.vel_hist.from_numpy(np.ascontiguousarray(state.vel_hist, dtype=np.float32))
        self.flag.fill(0)
        self._check_kernel()

    def unstable(self) -> np.ndarray:
        """(B,) bool: NaN, a particle faster than unstable_speed, or an edge strained past
        unstable_strain since the last reset/set_state."""
        return self.flag.to_numpy().astype(bool)

    # ----------------------------------------------------------------------------------------
    # internals
    # ----------------------------------------------------------------------------------------

    def _check_array(self, name: str, value, shape: tuple[int, ...], finite: bool = True):
        arr = np.asarray(value, dtype=np.float32) if value is not None else None
        if arr is None or arr.shape != shape:
            got = None if arr is None else arr.shape
            raise ValueError(f"{name} must have shape {shape} (B={self.batch}), got {got}")
        if finite and not np.isfinite(arr).all():
            raise ValueError(f"{name} must be finite; got NaN or inf")
        return arr

    @ti.func
    def _scatter(self, b, i, u):
        """Add free particle i (displacement u from rest) to its clusters' moments. Each env is
        serial, so plain read-modify-write, not atomics; the order is fixed, so deterministic."""
        for m in range(self.pm_ptr[i], self.pm_ptr[i + 1]):
            k = self.pm_cl[m]
            wu = self.pm_w[m] * u
            self.acc_c[b, k] = self.acc_c[b, k] + wu
            self.acc_a[b, k] = self.acc_a[b, k] + wu.outer_product(self.pm_q[m])

    @ti.func
    def _fit(self, b, k, exact):
        """Cluster k's centroid displacement and rotation from its accumulated moments
        (A = S + sum w u q^T; at rest A = S is symmetric and R = I exactly), then clear them.

        ``exact`` (start of a control step): the polar factor of A by scaled Newton iteration,
        so no solver state outlives a step. Otherwise the rotation is tracked by warm-started
        rotation extraction (Mueller et al. 2016), cheap and robust for the nearly collinear
        clusters of thin branches."""
        a = self.cl_s[k] + self.acc_a[b, k]
        q = self.rot[b, k]
        if exact:
            q = _mat_quat(_polar(a, self.cfg.polar_iters))
        for _ in range(self.cfg.rotation_iters):
            q = _rotation_step(q, a)
        self.rot[b, k] = q
        # R - I, once per cluster, read by every member: goals are displacements from rest
        self.rmat[b, k] = _quat_mat(q) - ti.Matrix.identity(ti.f32, 3)
        self.cen[b, k] = self.acc_c[b, k]
        self.acc_c[b, k] = ti.Vector([0.0, 0.0, 0.0])
        self.acc_a[b, k] = ti.Matrix.zero(ti.f32, 3, 3)

    @ti.func
    def _push_out(self, x, e):
        """Project a point out of the capsule around axis centre e, along the normal."""
        out = x
        d = x - e
        rad = self.cfg.capsule_radius
        hl = self.cfg.capsule_half_length
        if d.dot(d) < (rad + hl) ** 2:  # cheap reject: most particles are far from the capsule
            u = ti.Vector(self._axis)
            t = ti.math.clamp(d.dot(u), -hl, hl)
            n = d - t * u
            dist = n.norm()
            if dist < rad:
                nn = ti.Vector(self._normal)  # any normal if the point is on the axis
                if dist > 1e-9:
                    nn = n / dist
                out = e + t * u + rad * nn
        return out

    @ti.kernel
    def _step_kernel(self, act: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        h = self._h
        damp = self._damp
        g = ti.Vector([0.0, 0.0, self.cfg.gravity])
        n_sub = self.cfg.substeps
        vmax2 = self.cfg.unstable_speed**2
        ti.loop_config(block_dim=1)
        # Taichi's CPU backend runs a parallel range of fewer than ~1000 items on one thread:
        # pad the env loop with idle iterations so the envs spread over all threads.
        for b, j in ti.ndrange(self.batch, self._pad):
            if j == 0:
                fast = 0
                e0 = self.ee[b]
                da = ti.Vector([act[b, 0], act[b, 1], act[b, 2]])
                for k in range(self._c):
                    self.acc_c[b, k] = ti.Vector([0.0, 0.0, 0.0])
                    self.acc_a[b, k] = ti.Matrix.zero(ti.f32, 3, 3)
                for i in range(self._p):
                    self.x_start[b, i] = self.x[b, i]
                    if self.free[i]:  # pinned particles have u = 0 and add nothing
                        self._scatter(b, i, self.x[b, i] - self.rest[i])
                for k in range(self._c):
                    self._fit(b, k, True)
                n_it = self.cfg.solver_iterations
                for s in range(n_sub):
                    e = e0 + da * ((s + 1.0) / n_sub)
                    for i in range(self._p):
                        if self.free[i]:
                            r = self.rmat[b, self.home[i]]
                            v = (self.v[b, i] - h * (r @ g)) * damp  # g - R g = -(R - I) g
                            x = self.x[b, i]
                            self.x_prev[b, i] = x
                            x += h * v
                            self.x[b, i] = x
                            self._scatter(b, i, x - self.rest[i])
                    for it in range(n_it):
                        for k in range(self._c):
                            self._fit(b, k, False)
                        for i in range(self._p):
                            if self.free[i]:
                                # goal and position as displacements from rest (exact at rest)
                                goal = ti.Vector([0.0, 0.0, 0.0])
                                for m in range(self.pm_ptr[i], self.pm_ptr[i + 1]):
                                    k = self.pm_cl[m]
                                    goal += self.cen[b, k] + self.rmat[b, k] @ self.pm_q[m]
                                rest = self.rest[i]
                                u = self.x[b, i] - rest
                                u += self.stiff[i] * (goal * self.inv_count[i] - u)
                                x = self._push_out(rest + u, e)
                                self.x[b, i] = x
                                if it < n_it - 1:  # moments for the next sweep, in the same pass
                                    self._scatter(b, i, x - rest)
                    for i in range(self._p):
                        if self.free[i]:
                            v = (self.x[b, i] - self.x_prev[b, i]) / h
                            self.v[b, i] = v
                            if v.dot(v) > vmax2:  # checked every substep: a spike may not last
                                fast = 1
                self._finish(b, e0 + da, da, fast)

    @ti.func
    def _finish(self, b, e_end, da, fast):
        """Histories and the stability check after a control step."""
        dt = self.cfg.dt
        hist = self.history
        self.ee[b] = e_end
        for j in range(hist - 1):
            self.ee_hist[b, hist - 1 - j] = self.ee_hist[b, hist - 2 - j]
        self.ee_hist[b, 0] = da / dt
        bad = fast
        for i in range(self._p):
            for j in range(hist - 1):
                self.vel_hist[b, i, hist - 1 - j] = self.vel_hist[b, i, hist - 2 - j]
            x = self.x[b, i]
            self.vel_hist[b, i, 0] = (x - self.x_start[b, i]) / dt
            if _nonfinite(x) or _nonfinite(self.v[b, i]):
                bad = 1
        for m in range(self._e):
            ij = self.edge[m]
            length = (self.x[b, ij[0]] - self.x[b, ij[1]]).norm()
            if ti.abs(length / self.rest_len[m] - 1.0) > self.cfg.unstable_strain:
                bad = 1
        if bad:
            self.flag[b] = 1

    @ti.kernel
    def _check_kernel(self):
        """Flag envs whose loaded state is already non-finite."""
        ti.loop_config(block_dim=1)
        # Taichi's CPU backend runs a parallel range of fewer than ~1000 items on one thread:
        # pad the env loop with idle iterations so the envs spread over all threads.
        for b, j in ti.ndrange(self.batch, self._pad):
            if j == 0:
                bad = 0
                for i in range(self._p):
                    if _nonfinite(self.x[b, i]) or _nonfinite(self.v[b, i]):
                        bad = 1
                if bad:
                    self.flag[b] = 1


def approach(tree: Tree, cfg: SimConfig, particle: int, gap: float = 0.01):
    """A capsule start beside ``particle`` and a unit push direction that bends its branch.

    The direction is perpendicular to the capsule axis and to the branch there, so a push along
    it bends the branch instead of sliding along it; the capsule starts ``gap`` short of contact,
    on whichever side leaves it clearer of the rest of the tree (upward on a tie).
    """
    if not 0 <= particle < tree.n_particles:
        raise ValueError(f"particle must be in [0, {tree.n_particles}), got {particle}")
    s = int(tree.slice_of[particle])
    par = int(tree.slice_parent[s])
    tangent = tree.slice_center[s] - tree.slice_center[par] if par >= 0 else np.array([0, 0, 1.0])
    axis = axis_vector(cfg.capsule_axis)
    d = np.cross(axis, tangent)
    if np.linalg.norm(d) < 1e-6 * np.linalg.norm(tangent):
        d = np.cross(axis, [0.0, 0.0, 1.0]) if cfg.capsule_axis != "z" else np.array([1.0, 0, 0])
    d = d / np.linalg.norm(d)
    if d[2] < 0:
        d = -d
    best = None
    for cand in (d, -d):
        start = tree.rest[particle] - cand * (cfg.capsule_radius + gap)
        clear = capsule_distance(tree.rest, start, axis, cfg.capsule_half_length).min()
        if best is None or clear > best[0] + 1e-3:
            best = (clear, start, cand)
    _, start, d = best
    return start.astype(np.float32), d.astype(np.float32)
