"""The world's Taichi kernels, over packed ndarrays (see ``qgmg.sim.world`` for the physics).

Every array is a kernel argument, not a field, so each kernel compiles once per process (and is
kept in Taichi's offline cache) whatever the tree or batch: worlds of any shape share it. The
packing (``qgmg.sim.packing``) keeps the argument count, and so the launch cost, low. A control
step is one launch; each env runs serially inside it, so no atomics and bit-identical results
for any thread count and batch composition.

Two kernels: ``step_kernel`` (one control step of every env) and ``check_kernel`` (flag a loaded
state that is already non-finite). The step's pieces are ``@ti.func``s in ``kernel_rods`` (the
elastic rods) and ``kernel_contact`` (the capsule), over ``kernel_math``; Taichi inlines them, so
the compiled step is the same one kernel it would be were they written here.
"""

import taichi as ti

from qgmg.sim.kernel_contact import _contact_set, _contact_solve, _gap
from qgmg.sim.kernel_math import _bot, _nonfinite, _qconj, _qmul, _qturn, _rme, _top, _tri
from qgmg.sim.kernel_rods import _energy, _factor, _fit, _gradient, _rm, _set_q, _strain
from qgmg.sim.packing import (
    BD_Q,
    BD_U,
    BD_V,
    BD_W,
    CF_LEV,
    CF_NRM,
    F1,
    F2,
    F3,
    FS_C0,
    FS_LAM,
    FS_PEN,
    FS_Q0,
    FS_QT,
    FS_T0,
    FS_U0,
    FS_UT,
    I1,
    I2,
    I3,
    I_B,
    I_F,
    I_H,
    I_IT,
    I_P,
    I_PAD,
    I_S,
    I_SUB,
    M6A,
    P_DAMP,
    P_DT,
    P_EFLOOR,
    P_EGAIN,
    P_G,
    P_H,
    P_TURN,
    P_VMAX,
    PX_S,
    PX_V,
    PX_X,
    SF_M,
    SF_REACH,
    SI_PF,
    SI_SLICE,
    SP_OFF,
    SP_REST,
    V6A2,
    V6A3,
    VE,
    VH,
    _d3,
    _d4,
    _g3,
    _s3,
    _s4,
)

# --------------------------------------------------------------------------------------------
# the control step
# --------------------------------------------------------------------------------------------


@ti.kernel
def step_kernel(
    act: F2,
    fp: F1,
    ip: I1,
    sf: F2,
    si: I2,
    ss: F2,
    ssi: I2,
    sp: F2,
    spi: I2,
    px: F3,
    vhist: VH,
    ee: VE,
    envi: I2,
    envf: F2,
    body: F3,
    fs: F3,
    mats: M6A,
    vecs: V6A3,
    cint: I3,
    cf: F3,
    cjac: V6A2,
    cw: F3,
    cpb: I3,
    cpv: V6A3,
):
    """One control step of every env (see ``qgmg.sim.world``)."""
    h = fp[P_H]
    g = ti.Vector([0.0, 0.0, fp[P_G]])
    n_sub, n_it = ip[I_SUB], ip[I_IT]
    nf, ns, npart, hist = ip[I_F], ip[I_S], ip[I_P], ip[I_H]
    ti.loop_config(block_dim=1)
    # Taichi's CPU backend runs a parallel range of fewer than ~1000 items on one thread:
    # pad the env loop with idle iterations so the envs spread over all threads.
    for b, j in ti.ndrange(ip[I_B], ip[I_PAD]):
        if j == 0:
            e0 = ee[b, 0]
            da = ti.Vector([act[b, 0], act[b, 1], act[b, 2]])
            for i in range(npart):
                _s3(px, b, i, PX_S, _d3(px, b, i, PX_X))
            _fit(b, ns, ss, ssi, sp, px, body)
            e_start = 0.0
            work = 0.0
            fast = 0
            # phase -1: the energy the step starts with; phases 0..n_sub-1: substeps; n_sub:
            # the energy it ends with (one copy of each piece of code in the kernel)
            for ph in range(n_sub + 1):
                energy = 0.0
                if ph == 0 or ph == n_sub:
                    energy = _energy(b, nf, sf, si, body)
                if ph == 0:
                    e_start = energy
                if ph == n_sub:
                    envf[b, 0] = e_start
                    envf[b, 1] = energy
                    envf[b, 2] = work
                else:
                    e_prev = e0 + da * (ph / n_sub)
                    e = e0 + da * ((ph + 1.0) / n_sub)
                    for f in range(nf):  # start of the substep: pose, strain, overlap
                        s = si[f, SI_SLICE]
                        _s3(fs, b, f, FS_U0, _d3(body, b, s, BD_U))
                        _s4(fs, b, f, FS_Q0, _d4(body, b, s, BD_Q))
                        cp, th = _strain(b, f, sf, si, body)
                        _s3(fs, b, f, FS_C0, cp)
                        _s3(fs, b, f, FS_T0, th)
                        gap, _, _ = _gap(b, f, e_prev, fp, sf, si, ss, body)
                        fs[b, f, FS_PEN] = ti.max(-gap, 0.0)
                        fs[b, f, FS_LAM] = 0.0
                    for f in range(nf):  # predict: damping, gravity's change, inertia
                        s = si[f, SI_SLICE]
                        rm = _rm(body, b, s)
                        v = _d3(body, b, s, BD_V) * fp[P_DAMP] - h * (rm @ g)
                        w = _d3(body, b, s, BD_W) * fp[P_DAMP]
                        _s3(body, b, s, BD_V, v)
                        _s3(body, b, s, BD_W, w)
                        u = _d3(body, b, s, BD_U) + h * v
                        q = _qturn(_d4(body, b, s, BD_Q), h * w)
                        _s3(body, b, s, BD_U, u)
                        _set_q(body, b, s, q)
                        _s3(fs, b, f, FS_UT, u)
                        _s4(fs, b, f, FS_QT, q)
                    _factor(b, nf, fp, sf, si, body, mats)
                    n_c = 0
                    for _ in range(n_it):
                        n_c = _contact_set(
                            b, nf, e, fp, ip, sf, si, ss, body, fs, envi, cint, cf, cjac
                        )
                        _gradient(b, nf, fp, sf, si, body, fs, vecs)
                        for k in range(n_c):  # the contact forces found so far
                            f = cint[b, k, 0]
                            vecs[b, f, 0] -= cjac[b, k] * fs[b, f, FS_LAM]
                        for f in range(nf):  # forward half of the solve of H dx = -g
                            vecs[b, f, 0] = -vecs[b, f, 0]
                        for k in range(nf):
                            f = nf - 1 - k
                            y = _tri(mats[b, f, 0], vecs[b, f, 0], False)
                            vecs[b, f, 1] = y
                            pf = si[f, SI_PF]
                            if pf >= 0:
                                vecs[b, pf, 0] -= mats[b, f, 1].transpose() @ y
                        if n_c > 0:
                            _contact_solve(
                                b, n_c, ip, si, fs, mats, vecs, cint, cf, cjac, cw, cpb, cpv
                            )
                        turn = 0.0
                        for f in range(nf):  # back half of the solve
                            d = vecs[b, f, 1]
                            pf = si[f, SI_PF]
                            if pf >= 0:
                                d -= mats[b, f, 1] @ vecs[b, pf, 2]
                            d = _tri(mats[b, f, 0], d, True)
                            vecs[b, f, 2] = d
                            turn = ti.max(turn, _bot(d).norm())
                        # step-length control, then every body moved
                        scale = 1.0
                        if turn > fp[P_TURN]:
                            scale = fp[P_TURN] / turn
                        for f in range(nf):
                            d = vecs[b, f, 2] * scale
                            s = si[f, SI_SLICE]
                            _s3(body, b, s, BD_U, _d3(body, b, s, BD_U) + _top(d))
                            _set_q(body, b, s, _qturn(_d4(body, b, s, BD_Q), _bot(d)))
                    force = ti.Vector([0.0, 0.0, 0.0])
                    for k in range(n_c):  # the contact forces' work on their points
                        f = cint[b, k, 0]
                        s = si[f, SI_SLICE]
                        lam = fs[b, f, FS_LAM]
                        r1 = _rm(body, b, s)
                        r0 = _rme(_d4(fs, b, f, FS_Q0))
                        lev = _d3(cf, b, k, CF_LEV)
                        disp = _d3(body, b, s, BD_U) - _d3(fs, b, f, FS_U0) + (r1 - r0) @ lev
                        nrm = _d3(cf, b, k, CF_NRM)
                        work += lam * nrm.dot(disp)
                        force += lam * nrm
                    for k in ti.static(range(3)):
                        envf[b, 3 + k] = force[k]
                    for f in range(nf):  # velocities; gravity's work; runaway speed
                        s = si[f, SI_SLICE]
                        rm0 = _rme(_d4(fs, b, f, FS_Q0))
                        du = _d3(body, b, s, BD_U) - _d3(fs, b, f, FS_U0)
                        work += (-sf[f, SF_M] * (rm0 @ g)).dot(du)
                        v = du / h
                        dq = _qmul(_d4(body, b, s, BD_Q), _qconj(_d4(fs, b, f, FS_Q0)))
                        if dq[0] < 0:
                            dq = -dq
                        w = ti.Vector([dq[1], dq[2], dq[3]]) * (2.0 / h)
                        _s3(body, b, s, BD_V, v)
                        _s3(body, b, s, BD_W, w)
                        if v.norm() + w.norm() * sf[f, SF_REACH] > fp[P_VMAX]:
                            fast = 1
            # particles ride their slices; histories
            bad = 0
            dt = fp[P_DT]
            for i in range(npart):
                xi = _g3(sp, i, SP_REST)
                vi = ti.Vector([0.0, 0.0, 0.0])
                if spi[i, 1]:
                    s = spi[i, 0]
                    rm = _rm(body, b, s)
                    o = _g3(sp, i, SP_OFF)
                    xi = xi + _d3(body, b, s, BD_U) + rm @ o
                    vi = _d3(body, b, s, BD_V) + _d3(body, b, s, BD_W).cross(rm @ o + o)
                _s3(px, b, i, PX_X, xi)
                _s3(px, b, i, PX_V, vi)
                if _nonfinite(xi) or _nonfinite(vi):
                    bad = 1
                for k in range(hist - 1):
                    vhist[b, i, hist - 1 - k] = vhist[b, i, hist - 2 - k]
                vhist[b, i, 0] = (xi - _d3(px, b, i, PX_S)) / dt
            ee[b, 0] = e0 + da
            for k in range(hist - 1):
                ee[b, hist - k] = ee[b, hist - 1 - k]
            ee[b, 1] = da / dt
            code = 0
            e_end = envf[b, 1]
            excess = e_end - e_start - work
            allowed = fp[P_EGAIN] * (e_start + ti.max(work, 0.0))
            if bad:
                code = 1
            elif fast:
                code = 2
            elif excess > allowed + fp[P_EFLOOR]:
                code = 3
            if envi[b, 0] == 0:
                envi[b, 0] = code


@ti.kernel
def check_kernel(ip: I1, px: F3, envi: I2):
    """Flag envs whose loaded state is already non-finite."""
    ti.loop_config(block_dim=1)
    for b, j in ti.ndrange(ip[I_B], ip[I_PAD]):
        if j == 0:
            bad = 0
            for i in range(ip[I_P]):
                if _nonfinite(_d3(px, b, i, PX_X)) or _nonfinite(_d3(px, b, i, PX_V)):
                    bad = 1
            envi[b, 0] = bad
