"""The world's control step in vectorised numpy: the test oracle and the benchmark's reference.

Same physics, layout and order of operations as ``qgmg.sim.world.World`` (see its docstring),
vectorised over envs and bodies; the tree solve runs level by level (all bodies of one height
above the leaves at once) where the kernel runs body by body, and the contact solve over the
padded contact lists of all envs at once. Float32 throughout, like the kernels.
"""

from __future__ import annotations

import numpy as np

from qgmg.config import SimConfig
from qgmg.sim.capsule import AXES
from qgmg.sim.layout import build_layout, contact_margin
from qgmg.sim.rotations import from_matrix, qconj, qlog, qmul, qturn_world, rot_minus_eye
from qgmg.sim.state import State
from qgmg.sim.tree import Tree

F32 = np.float32


def _mv(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", m, v)


def _mtv(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ji,...j->...i", m, v)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...jk->...ik", a, b)


def _cross_matrix(v: np.ndarray) -> np.ndarray:
    z = np.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def segment_closest(e, u, half, x, d, hl):
    """Closest points of the capsule axis e + s u (|s| <= half) and the body axes x + t d
    (|t| <= hl): returns (s, t, distance, unit normal from the capsule axis to the body)."""
    w0 = x - e
    b = np.sum(u * d, -1)
    dd = np.sum(u * w0, -1)
    ee = np.sum(d * w0, -1)
    denom = 1.0 - b * b
    s = np.where(denom > 1e-6, np.clip((dd - b * ee) / np.maximum(denom, 1e-6), -half, half), 0.0)
    t = np.clip(b * s - ee, -hl, hl)
    s = np.clip(b * t + dd, -half, half)
    diff = w0 + t[..., None] * d - s[..., None] * u
    dist = np.linalg.norm(diff, axis=-1)
    n = diff / np.maximum(dist, 1e-9)[..., None]
    return s.astype(F32), t.astype(F32), dist.astype(F32), n.astype(F32)


class NumpyWorld:
    """A numpy twin of ``World`` with the same ``reset``/``step``/``get_state``/``set_state``."""

    def __init__(self, tree: Tree, cfg: SimConfig, batch: int):
        if batch < 1:
            raise ValueError(f"NumpyWorld batch must be >= 1, got {batch}")
        self.tree, self.cfg, self.batch = tree, cfg, int(batch)
        lay = build_layout(tree, cfg)
        self.layout = lay
        rods = lay.rods
        fi = lay.body_of_free.astype(np.int64)
        self.fi = fi
        self.n_bodies = rods.n_bodies
        self.pf = lay.parent_free.astype(np.int64)
        self.has_joint = lay.parent >= 0
        self.par = np.maximum(lay.parent, 0).astype(np.int64)
        self.c = rods.center.astype(F32)
        self.mass = rods.mass[fi].astype(F32)
        self.inertia = rods.inertia[fi].astype(F32)
        self.ja = rods.joint_child[fi].astype(F32)
        self.jb = rods.joint_parent[fi].astype(F32)
        self.kp = rods.k_pos[fi].astype(F32)
        self.kr = rods.k_rot[fi].astype(F32)
        self.rc = rods.contact_radius[fi].astype(F32)
        self.h = F32(lay.h)
        self.bh = F32(cfg.stiffness_damping / lay.h)
        self.damp = F32(np.exp(-cfg.mass_damping * lay.h))
        self.g = np.array([0.0, 0.0, cfg.gravity], F32)
        self.cap_axis = np.array(AXES[cfg.capsule_axis], F32)
        self.margin = F32(contact_margin(cfg))
        self.body_of = lay.body_of.astype(np.int64)
        from qgmg.sim.world import default_ee

        self._default_ee = default_ee(tree, cfg)
        self.reset()

    # ---------------------------------------------------------------- API

    def reset(self, ee_pos: np.ndarray | None = None) -> None:
        """All envs to rest; capsules at ``ee_pos`` (B,3) or clear of the tree."""
        b, p, h = self.batch, len(self.layout.rest), self.cfg.velocity_history
        ee = np.tile(self._default_ee, (b, 1)) if ee_pos is None else np.asarray(ee_pos)
        zeros = np.zeros((b, p, 3), F32)
        rest = np.broadcast_to(self.layout.rest, (b, p, 3))
        self.set_state(State(rest, zeros, ee, np.zeros((b, h, 3)), np.zeros((b, p, h, 3))))

    def set_state(self, state: State) -> None:
        """Load a copy of ``state``."""
        if len(state) != self.batch or state.n_particles != len(self.layout.rest):
            raise ValueError(f"state must have B={self.batch}, P={len(self.layout.rest)}")
        s = state.copy()
        self.x, self.v, self.ee = s.pos, s.vel, s.ee_pos
        self.ee_hist, self.vel_hist = s.ee_hist, s.vel_hist
        bad = ~np.isfinite(self.x).all((1, 2)) | ~np.isfinite(self.v).all((1, 2))
        self.reason = np.where(bad, 1, 0).astype(np.int8)

    def get_state(self) -> State:
        """A copy of the state."""
        return State(self.x, self.v, self.ee, self.ee_hist, self.vel_hist).copy()

    def unstable(self) -> np.ndarray:
        """(B,) bool; ``self.reason`` holds the index into ``UNSTABLE_REASONS`` as in World."""
        return self.reason > 0

    # ---------------------------------------------------------------- physics

    def fit(self):
        """Every slice's pose and velocity from its particles (rigid fit; see the layout)."""
        lay = self.layout
        starts = lay.p_ptr[:-1]
        counts = np.diff(lay.p_ptr).astype(F32)[:, None]
        d = (self.x - lay.rest).astype(F32)
        dbar = np.add.reduceat(d, starts, axis=1) / counts  # (B, S, 3)
        rel = d - dbar[:, self.body_of]
        dm = np.add.reduceat(rel[..., :, None] * lay.fit_w[:, None, :], starts, axis=1)
        frame = lay.fit_frame
        m = frame[:, :, :2] + dm  # (B, S, 3, 2)
        a = np.einsum("zsia,zsic->zsac", m, m)
        det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
        sq = np.sqrt(np.maximum(det, 0))
        tt = np.sqrt(np.maximum(a[..., 0, 0] + a[..., 1, 1] + 2 * sq, 0))
        # (A + sqrt(det) I) / t is sqrt(A); its inverse is t adj(A + s I) / det(A + s I)
        p00, p11, p01 = a[..., 0, 0] + sq, a[..., 1, 1] + sq, a[..., 0, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            k = tt / (p00 * p11 - p01 * p01)
        inv = np.stack([np.stack([p11, -p01], -1), np.stack([-p01, p00], -1)], -2)
        uu = np.einsum("zsia,zsac->zsic", m, inv * k[..., None, None])
        u3 = np.cross(uu[..., 0], uu[..., 1])
        full = np.concatenate([uu, u3[..., None]], -1)  # (B, S, 3, 3)
        rot = np.einsum("zsij,skj->zsik", full, frame)
        with np.errstate(invalid="ignore"):
            q = from_matrix(rot).astype(F32)
        still = np.all(dm == 0, axis=(-1, -2))
        q = np.where(still[..., None], np.array([1, 0, 0, 0], F32), q)
        rm = rot_minus_eye(q)
        u = (dbar - _mv(rm, lay.fit_mean)).astype(F32)
        vbar = np.add.reduceat(self.v, starts, axis=1) / counts
        rr = rm + np.eye(3, dtype=F32)
        r = _mv(rr[:, self.body_of], lay.offset - lay.fit_mean[self.body_of])
        mom = np.add.reduceat(np.cross(r, self.v - vbar[:, self.body_of]), starts, axis=1)
        w = _mv(rr, _mv(lay.fit_inertia_inv, _mtv(rr, mom)))
        v = vbar - np.cross(w, _mv(rr, lay.fit_mean))
        pinned = self.layout.rods.pinned
        u[:, pinned] = 0
        q[:, pinned] = np.array([1, 0, 0, 0], F32)
        v[:, pinned] = 0
        w[:, pinned] = 0
        return u, q, v.astype(F32), w.astype(F32)

    def _strain(self, u, q):
        """Per free body: its joint's positional strain (parent frame) and rotation vector."""
        fi, par = self.fi, self.par
        rs, rp = rot_minus_eye(q[:, fi]), rot_minus_eye(q[:, par])
        cw = u[:, fi] - u[:, par] + _mv(rs, self.ja) - _mv(rp, self.jb)
        cp = _mtv(rp, cw) + cw  # R_p^T C = (R_p - I)^T C + C
        th = qlog(qmul(qconj(q[:, par]), q[:, fi]))
        mask = self.has_joint[None, :, None]
        return np.where(mask, cp, 0).astype(F32), np.where(mask, th, 0).astype(F32)

    def energy(self, u, q, v, w):
        """(B,) kinetic plus elastic energy (J)."""
        fi = self.fi
        rr = rot_minus_eye(q[:, fi]) + np.eye(3, dtype=F32)
        wl = _mtv(rr, w[:, fi])
        kin = 0.5 * (self.mass * np.sum(v[:, fi] ** 2, -1)).sum(1)
        kin += 0.5 * np.einsum("bfi,fij,bfj->b", wl, self.inertia, wl)
        cp, th = self._strain(u, q)
        el = 0.5 * np.einsum("bfi,fij,bfj->b", cp, self.kp, cp)
        el += 0.5 * np.einsum("bfi,fij,bfj->b", th, self.kr, th)
        return (kin + el).astype(F32)

    def _gradient(self, u, q, ut, qt, c0, t0):
        """(B, F, 6) gradient of the substep's energy: world-frame (force, torque) residuals."""
        fi, par, pf = self.fi, self.par, self.pf
        h2 = self.h * self.h
        rs = rot_minus_eye(q[:, fi]) + np.eye(3, dtype=F32)
        g = np.zeros(u.shape[:1] + (len(fi), 6), F32)
        g[..., :3] = (self.mass[:, None] / h2) * (u[:, fi] - ut[:, fi])
        iw = _mm(_mm(rs, self.inertia), np.swapaxes(rs, -1, -2))
        g[..., 3:] = _mv(iw, qlog(qmul(q[:, fi], qconj(qt[:, fi])))) / h2
        cp, th = self._strain(u, q)
        rp = rot_minus_eye(q[:, par]) + np.eye(3, dtype=F32)
        fw = _mv(rp, _mv(self.kp, cp + self.bh * (cp - c0)))
        cw = _mv(rp, cp)
        tau = _mv(self.kr, th + self.bh * (th - t0))
        tw = _mv(rp, tau + 0.5 * np.cross(th, tau))
        arm_a, arm_b = _mv(rs, self.ja), _mv(rp, self.jb)
        g[..., :3] += fw
        g[..., 3:] += np.cross(arm_a, fw) + tw
        gp = np.zeros_like(g)
        gp[..., :3] = -fw
        gp[..., 3:] = -np.cross(arm_b, fw) + np.cross(fw, cw) - tw
        ok = self.has_joint & (pf >= 0)
        np.add.at(g, (slice(None), pf[ok]), gp[:, ok])
        return g

    def _factor(self, u, q):
        """The substep's Gauss-Newton matrix at pose (u, q), assembled and factored leaves first:
        (inverse eliminated diagonal blocks, L = D^-1 H[f, parent], H[f, parent])."""
        fi, par, pf = self.fi, self.par, self.pf
        b, f = u.shape[0], len(fi)
        h2 = self.h * self.h
        c = F32(1.0) + self.bh
        eye = np.eye(3, dtype=F32)
        rs = rot_minus_eye(q[:, fi]) + eye
        rp = rot_minus_eye(q[:, par]) + eye
        d = np.zeros((b, f, 6, 6), F32)
        d[..., :3, :3] = (self.mass / h2)[:, None, None] * eye
        d[..., 3:, 3:] = _mm(_mm(rs, self.inertia), np.swapaxes(rs, -1, -2)) / h2
        kp = _mm(_mm(rp, self.kp), np.swapaxes(rp, -1, -2))
        dq = qmul(qconj(q[:, par]), q[:, fi])
        th = 2.0 * np.where(dq[..., :1] < 0, -dq[..., 1:], dq[..., 1:])  # first order suffices
        t = _mm(eye - 0.5 * _cross_matrix(th), np.swapaxes(rp, -1, -2))
        kr = _mm(_mm(np.swapaxes(t, -1, -2), self.kr), t)
        jc = np.zeros((b, f, 3, 6), F32)
        jc[..., :3] = eye
        jc[..., 3:] = -_cross_matrix(_mv(rs, self.ja))
        jp = np.zeros((b, f, 3, 6), F32)
        jp[..., :3] = -eye
        jp[..., 3:] = _cross_matrix(_mv(rp, self.jb))
        jt = np.swapaxes
        dc = _mm(_mm(jt(jc, -1, -2), kp), jc)
        dc[..., 3:, 3:] += kr
        dp = _mm(_mm(jt(jp, -1, -2), kp), jp)
        dp[..., 3:, 3:] += kr
        o = _mm(_mm(jt(jc, -1, -2), kp), jp)
        o[..., 3:, 3:] -= kr
        mask = self.has_joint[None, :, None, None]
        d += c * np.where(mask, dc, 0)
        up = self.has_joint & (pf >= 0)
        np.add.at(d, (slice(None), pf[up]), c * dp[:, up])
        o = np.where((up)[None, :, None, None], c * o, 0).astype(F32)
        d_inv = np.zeros_like(d)
        lfac = np.zeros_like(d)
        for lvl in self.layout.levels:
            d_inv[:, lvl] = np.linalg.inv(d[:, lvl]).astype(F32)
            lfac[:, lvl] = _mm(d_inv[:, lvl], o[:, lvl])
            upl = lvl[pf[lvl] >= 0]
            np.add.at(d, (slice(None), pf[upl]), -_mm(jt(o[:, upl], -1, -2), lfac[:, upl]))
        return d_inv, lfac, o

    def _solve(self, fac, r):
        """H^-1 r over the tree (r: (..., F, 6) with any leading batch shape matching B)."""
        d_inv, lfac, o = fac
        pf = self.pf
        extra = r.ndim - 3
        ex = (slice(None),) * (extra + 1)

        def blk(m, idx):
            return m[(slice(None),) + (None,) * extra + (idx,)]

        r = r.copy()
        y = np.zeros_like(r)
        for lvl in self.layout.levels:
            y[ex + (lvl,)] = _mv(blk(d_inv, lvl), r[ex + (lvl,)])
            upl = lvl[pf[lvl] >= 0]
            add = -_mtv(blk(o, upl), y[ex + (upl,)])
            np.add.at(r, ex + (pf[upl],), add)
        x = np.zeros_like(r)
        for lvl in reversed(self.layout.levels):
            up = pf[lvl] >= 0
            xp = np.where(up[:, None], x[ex + (np.maximum(pf[lvl], 0),)], 0)
            x[ex + (lvl,)] = y[ex + (lvl,)] - _mv(blk(lfac, lvl), xp)
        return x

    def _gaps(self, u, q, e):
        """Every free body's gap to the capsule (m, < 0 inside), the normal from the capsule
        axis, and the contact point's offset from the body centre (world and body frame)."""
        cfg, fi, lay = self.cfg, self.fi, self.layout
        rr = rot_minus_eye(q[:, fi]) + np.eye(3, dtype=F32)
        mid = self.c[fi] + u[:, fi] + _mv(rr, lay.seg_mid)
        d = _mv(rr, lay.seg_dir)
        _, t, dist, n = segment_closest(
            e[:, None, :], self.cap_axis, F32(cfg.capsule_half_length), mid, d, lay.seg_half
        )
        gap = dist - (F32(cfg.capsule_radius) + self.rc)
        lever = lay.seg_mid + t[..., None] * lay.seg_dir
        return gap, n, _mv(rr, lever), lever

    def _contact_set(self, u, q, e, lam, allow):
        """Bodies near the capsule (gap below the margin) or pushed already this substep, in
        order, padded over envs: (order, valid, gap + allowance, normal, arm, Jacobian row)."""
        b = self.batch
        gap, n, arm, lever = self._gaps(u, q, e)
        near = (gap < self.margin) | (lam > 0)
        counts = np.minimum(near.sum(1), self.cfg.max_contacts)
        nc = int(counts.max())
        if nc == 0:
            return None
        order = np.argsort(~near, axis=1, kind="stable")[:, :nc]  # near first, in body order
        valid = np.arange(nc)[None, :] < counts[:, None]
        bi = np.arange(b)[:, None]
        nk, ak = n[bi, order], arm[bi, order]
        jac = np.concatenate([nk, np.cross(ak, nk)], -1).astype(F32)
        jac = np.where(valid[..., None], jac, 0)
        gk = np.where(valid, gap[bi, order] + allow[bi, order], 0)
        return order, valid, gk, nk, lever[bi, order], jac

    def _contact_step(self, fac, cs, g, lam):
        """This iteration's step with contacts: the elastic step -H^-1 g, plus the response to
        new contact forces found by projected Gauss-Seidel so every gap after the step is >= 0
        (forces >= 0 in total). Updates ``lam``; returns the step (B, F, 6)."""
        order, valid, gk, _, _, jac = cs
        b, nc = order.shape
        f = len(self.fi)
        bi = np.arange(b)[:, None]
        step = self._solve(fac, -g)
        rhs = np.zeros((b, nc, f, 6), F32)
        rhs[bi, np.arange(nc)[None, :], order] = jac
        cols = self._solve(fac, rhs)  # (B, C, F, 6): H^-1 J_l^T
        at = cols[bi[:, :, None], np.arange(nc)[None, :, None], order[:, None, :]]  # [b, l, k]
        wm = np.einsum("zki,zlki->zkl", jac, at)
        gap = gk + np.sum(jac * step[bi, order], -1)
        lk = np.where(valid, lam[bi, order], 0)
        delta = np.zeros((b, nc), F32)
        for _ in range(self.cfg.contact_iterations):
            for k in range(nc):
                res = gap[:, k] + np.sum(wm[:, k] * delta, 1)
                wkk = np.where(valid[:, k], wm[:, k, k], 1)
                new = np.maximum(delta[:, k] - res / wkk, -lk[:, k])
                delta[:, k] = np.where(valid[:, k], new, 0)
        lam[bi, order] = np.where(valid, lk + delta, lam[bi, order])
        return step + np.einsum("zlfi,zl->zfi", cols, delta)

    def _apply(self, u, q, delta):
        """Move every free body by its world-frame (displacement, rotation) ``delta``, scaled
        down per env so no body turns more than ``max_turn`` (step-length control)."""
        fi = self.fi
        turn = np.linalg.norm(delta[..., 3:], axis=-1).max(-1)
        lim = F32(self.cfg.max_turn)
        scale = np.where(turn > lim, lim / np.maximum(turn, 1e-30), 1).astype(F32)
        delta = delta * scale[:, None, None]
        u[:, fi] = u[:, fi] + delta[..., :3]
        q[:, fi] = qturn_world(q[:, fi], delta[..., 3:]).astype(F32)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """One control step for all envs; returns the unstable flags."""
        cfg, lay, fi = self.cfg, self.layout, self.fi
        a = np.clip(np.asarray(actions, F32), -cfg.max_action, cfg.max_action)
        if a.shape != (self.batch, 3) or not np.isfinite(a).all():
            raise ValueError(f"actions must be finite with shape ({self.batch}, 3)")
        x_start = self.x.copy()
        e0 = self.ee.copy()
        u, q, v, w = self.fit()
        e_start = self.energy(u, q, v, w)
        work = np.zeros(self.batch, np.float64)
        fast = np.zeros(self.batch, bool)
        h = self.h
        bi = np.arange(self.batch)[:, None]
        pen = np.maximum(-self._gaps(u, q, e0)[0], 0)  # overlaps the step starts with
        dep = F32(cfg.depenetration_speed * lay.h)
        for sub in range(cfg.substeps):
            e = (e0 + a * F32((sub + 1.0) / cfg.substeps)).astype(F32)
            u0, q0 = u.copy(), q.copy()
            c0, t0 = self._strain(u, q)
            rm = rot_minus_eye(q[:, fi])
            v[:, fi] = v[:, fi] * self.damp - h * _mv(rm, self.g)
            w[:, fi] = w[:, fi] * self.damp
            grav = -_mv(rm, self.g) * self.mass[:, None]
            u[:, fi] = u[:, fi] + h * v[:, fi]
            q[:, fi] = qturn_world(q[:, fi], h * w[:, fi]).astype(F32)
            ut, qt = u.copy(), q.copy()
            fac = self._factor(u, q)
            lam = np.zeros((self.batch, len(fi)), F32)
            allow = np.maximum(pen - dep, 0).astype(F32)
            cs = None
            for _ in range(cfg.solver_iterations):
                cs = self._contact_set(u, q, e, lam, allow)
                g = self._gradient(u, q, ut, qt, c0, t0)
                if cs is None:
                    self._apply(u, q, self._solve(fac, -g))
                    continue
                order, jac = cs[0], cs[5]
                np.add.at(g, (bi, order), -jac * lam[bi, order][..., None])
                self._apply(u, q, self._contact_step(fac, cs, g, lam))
            pen = np.maximum(-self._gaps(u, q, e)[0], 0)
            if cs is not None:  # work of the contact forces on their points this substep
                order, valid, _, n, lever, _ = cs
                sl = fi[order]
                r1 = rot_minus_eye(q[bi, sl])
                r0 = rot_minus_eye(q0[bi, sl])
                disp = u[bi, sl] - u0[bi, sl] + _mv(r1 - r0, lever)
                lk = np.where(valid, lam[bi, order], 0)
                work += np.sum(lk * np.sum(n * disp, -1), 1)
            work += np.sum(grav * (u[:, fi] - u0[:, fi]), (1, 2))
            v[:, fi] = (u[:, fi] - u0[:, fi]) / h
            dq = qmul(q[:, fi], qconj(q0[:, fi]))
            dq = np.where(dq[..., :1] < 0, -dq, dq)
            w[:, fi] = 2.0 * dq[..., 1:] / h
            speed = np.linalg.norm(v[:, fi], axis=-1)
            speed = speed + np.linalg.norm(w[:, fi], axis=-1) * lay.reach
            fast |= (speed > cfg.unstable_speed).any(1)
        e_end = self.energy(u, q, v, w)
        # particles ride their slices
        sl = self.body_of
        rm = rot_minus_eye(q[:, sl])
        off = lay.offset
        x = lay.rest + u[:, sl] + _mv(rm, off)
        vel = v[:, sl] + np.cross(w[:, sl], _mv(rm, off) + off)
        self.x = np.where(lay.pinned[None, :, None], lay.rest, x).astype(F32)
        self.v = np.where(lay.pinned[None, :, None], 0, vel).astype(F32)
        self.ee = (e0 + a).astype(F32)
        self.ee_hist = np.concatenate([(a / cfg.dt)[:, None], self.ee_hist[:, :-1]], 1)
        step_vel = ((self.x - x_start) / cfg.dt)[:, :, None]
        self.vel_hist = np.concatenate([step_vel, self.vel_hist[:, :, :-1]], 2)
        nonfinite = ~np.isfinite(self.x).all((1, 2)) | ~np.isfinite(self.v).all((1, 2))
        excess = e_end - e_start - work
        allowed = cfg.unstable_energy_gain * (e_start + np.maximum(work, 0))
        grew = excess > allowed + cfg.unstable_energy_floor
        code = np.where(nonfinite, 1, np.where(fast, 2, np.where(grew, 3, 0)))
        self.reason = np.where(self.reason > 0, self.reason, code).astype(np.int8)
        self.last_energy = (e_start, e_end, work)
        return self.unstable()
