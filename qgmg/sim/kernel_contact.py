"""The capsule contact's pieces of a control step, for one env b, serially: a body's gap to
the capsule, the set of contacts of an iteration, and their projected Gauss-Seidel solve through
the tree's factors.

``@ti.func``s inlined into ``qgmg.sim.kernels.step_kernel`` (see ``qgmg.sim.world`` for the
contact model).
"""

import taichi as ti

from qgmg.sim.kernel_math import _tri, _v6
from qgmg.sim.kernel_rods import _rm
from qgmg.sim.packing import (
    BD_U,
    CF_DEL,
    CF_GAP,
    CF_LEV,
    CF_NRM,
    FS_LAM,
    FS_PEN,
    I_C,
    I_CIT,
    P_AX,
    P_DEP,
    P_HL,
    P_MARGIN,
    P_RAD,
    SF_DIR,
    SF_HALF,
    SF_MID,
    SF_RC,
    SI_PF,
    SI_SLICE,
    SS_C,
    _d3,
    _g3,
    _s3,
)


@ti.func
def _gap(
    b,
    f,
    e,
    fp: ti.template(),
    sf: ti.template(),
    si: ti.template(),
    ss: ti.template(),
    body: ti.template(),
):
    """Body f's gap to the capsule at e (m), the normal from the capsule axis, and the contact
    point's lever (body frame); a cheap reject leaves far bodies at a large gap."""
    rad, hl = fp[P_RAD], fp[P_HL]
    s = si[f, SI_SLICE]
    gap = 1e6
    n = ti.Vector([0.0, 0.0, 1.0])
    lever = ti.Vector([0.0, 0.0, 0.0])
    centre = _g3(ss, s, SS_C) + _d3(body, b, s, BD_U)
    rc, half = sf[f, SF_RC], sf[f, SF_HALF]
    far = rad + rc + 2.0 * half + hl + fp[P_MARGIN]
    if (centre - e).norm_sqr() < far * far:
        rr = _rm(body, b, s) + ti.Matrix.identity(ti.f32, 3)
        mid = centre + rr @ _g3(sf, f, SF_MID)
        d = rr @ _g3(sf, f, SF_DIR)
        u = ti.Vector([fp[P_AX], fp[P_AX + 1], fp[P_AX + 2]])
        w0 = mid - e
        bb = u.dot(d)
        dd = u.dot(w0)
        ee = d.dot(w0)
        denom = 1.0 - bb * bb
        sp = 0.0
        if denom > 1e-6:
            sp = ti.math.clamp((dd - bb * ee) / denom, -hl, hl)
        t = ti.math.clamp(bb * sp - ee, -half, half)
        sp = ti.math.clamp(bb * t + dd, -hl, hl)
        diff = w0 + t * d - sp * u
        dist = diff.norm()
        n = diff / ti.max(dist, 1e-9)
        gap = dist - (rad + rc)
        lever = _g3(sf, f, SF_MID) + t * _g3(sf, f, SF_DIR)
    return gap, n, lever


@ti.func
def _contact_set(
    b,
    nf,
    e,
    fp: ti.template(),
    ip: ti.template(),
    sf: ti.template(),
    si: ti.template(),
    ss: ti.template(),
    body: ti.template(),
    fs: ti.template(),
    envi: ti.template(),
    cint: ti.template(),
    cf: ti.template(),
    cjac: ti.template(),
):
    """Bodies near the capsule or already pushed this substep, in body order (capped)."""
    n_c = 0
    for f in range(nf):
        gap, n, lever = _gap(b, f, e, fp, sf, si, ss, body)
        if (gap < fp[P_MARGIN] or fs[b, f, FS_LAM] > 0) and n_c < ip[I_C]:
            s = si[f, SI_SLICE]
            rr = _rm(body, b, s) + ti.Matrix.identity(ti.f32, 3)
            cint[b, n_c, 0] = f
            cf[b, n_c, CF_GAP] = gap + ti.max(fs[b, f, FS_PEN] - fp[P_DEP], 0.0)
            _s3(cf, b, n_c, CF_NRM, n)
            _s3(cf, b, n_c, CF_LEV, lever)
            cjac[b, n_c] = _v6(n, (rr @ lever).cross(n))
            n_c += 1
    envi[b, 1] = n_c
    return n_c


@ti.func
def _contact_solve(
    b,
    n_c,
    ip: ti.template(),
    si: ti.template(),
    fs: ti.template(),
    mats: ti.template(),
    vecs: ti.template(),
    cint: ti.template(),
    cf: ti.template(),
    cjac: ti.template(),
    cw: ti.template(),
    cpb: ti.template(),
    cpv: ti.template(),
):
    """Between the forward and back halves of the solve: each contact's column of L^-1 J^T
    along its path to the root, the gaps after the elastic step, projected Gauss-Seidel for the
    new forces (W = J H^-1 J^T = (L^-1 J^T)^T (L^-1 J^T)), and their response added into the
    forward-substituted right-hand side."""
    for k in range(n_c):
        z = cjac[b, k]
        f = cint[b, k, 0]
        n = 0
        while f >= 0:
            y = _tri(mats[b, f, 0], z, False)
            cpb[b, k, n] = f
            cpv[b, k, n] = y
            n += 1
            pf = si[f, SI_PF]
            if pf >= 0:
                z = -(mats[b, f, 1].transpose() @ y)
            f = pf
        cint[b, k, 1] = n
    for k in range(n_c):
        # the elastic step at this contact's body: back-substitution down its path
        n = cint[b, k, 1]
        d = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        for j in range(n):
            f = cpb[b, k, n - 1 - j]
            d2 = vecs[b, f, 1]
            if j > 0:
                d2 -= mats[b, f, 1] @ d
            d = _tri(mats[b, f, 0], d2, True)
        cf[b, k, CF_GAP] += cjac[b, k].dot(d)
        for m in range(n_c):
            # W_km: over the bodies both paths share (both run toward the root, indices
            # decreasing)
            i, j = 0, 0
            acc = 0.0
            nk, nm = cint[b, k, 1], cint[b, m, 1]
            while i < nk and j < nm:
                fk, fm = cpb[b, k, i], cpb[b, m, j]
                if fk == fm:
                    acc += cpv[b, k, i].dot(cpv[b, m, j])
                    i += 1
                    j += 1
                elif fk > fm:
                    i += 1
                else:
                    j += 1
            cw[b, k, m] = acc
        cf[b, k, CF_DEL] = 0.0
    for _ in range(ip[I_CIT]):
        for k in range(n_c):
            res = cf[b, k, CF_GAP]
            for m in range(n_c):
                res += cw[b, k, m] * cf[b, m, CF_DEL]
            lk = fs[b, cint[b, k, 0], FS_LAM]
            cf[b, k, CF_DEL] = ti.max(cf[b, k, CF_DEL] - res / cw[b, k, k], -lk)
    for k in range(n_c):
        dl = cf[b, k, CF_DEL]
        fs[b, cint[b, k, 0], FS_LAM] += dl
        for j in range(cint[b, k, 1]):
            f = cpb[b, k, j]
            vecs[b, f, 1] += dl * cpv[b, k, j]
