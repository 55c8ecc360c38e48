"""The elastic rods' pieces of a control step, for one env b, serially: a body's rotation,
joint stiffness and strain, the energy, the fit of every slice's pose to its particles, and the
Gauss-Newton system of the joints (assembled and factored over the tree, and its gradient).

``@ti.func``s inlined into ``qgmg.sim.kernels.step_kernel`` (see ``qgmg.sim.world`` for the
physics); the contact pieces are in ``qgmg.sim.kernel_contact``.
"""

import taichi as ti

from qgmg.sim.kernel_math import (
    _blocks,
    _chol_inv,
    _cross_m,
    _from_matrix,
    _lower,
    _qconj,
    _qlog,
    _qmul,
    _rme,
    _v6,
)
from qgmg.sim.packing import (
    BD_Q,
    BD_RM,
    BD_U,
    BD_V,
    BD_W,
    FS_C0,
    FS_QT,
    FS_T0,
    FS_UT,
    P_BH,
    P_H,
    PX_V,
    PX_X,
    SF_AX,
    SF_I,
    SF_JA,
    SF_JB,
    SF_K,
    SF_M,
    SI_PAR,
    SI_PF,
    SI_SLICE,
    SP_OFF,
    SP_REST,
    SP_W,
    SS_FRAME,
    SS_IINV,
    SS_MEAN,
    _d3,
    _d4,
    _d33,
    _g3,
    _g33,
    _s3,
    _s4,
)


@ti.func
def _set_q(body: ti.template(), b, s, q):
    """A body's rotation, and its R - I next to it."""
    _s4(body, b, s, BD_Q, q)
    rm = _rme(q)
    for r in ti.static(range(3)):
        for c in ti.static(range(3)):
            body[b, s, BD_RM + 3 * r + c] = rm[r, c]


@ti.func
def _rm(body: ti.template(), b, s):
    return _d33(body, b, s, BD_RM)


@ti.func
def _kmul(sf: ti.template(), f, o, v):
    """Joint f's stiffness times v (rest frame): positional at o = 0, rotational at o = 2; each is
    "across" (1 - t t^T) + "along" t t^T about the joint axis t."""
    t = _g3(sf, f, SF_AX)
    across = sf[f, SF_K + o]
    return across * v + ((sf[f, SF_K + o + 1] - across) * t.dot(v)) * t


@ti.func
def _strain(b, f, sf: ti.template(), si: ti.template(), body: ti.template()):
    """Joint f's positional strain (parent frame) and relative rotation vector."""
    cp = ti.Vector([0.0, 0.0, 0.0])
    th = ti.Vector([0.0, 0.0, 0.0])
    p = si[f, SI_PAR]
    if p >= 0:
        s = si[f, SI_SLICE]
        qs, qp = _d4(body, b, s, BD_Q), _d4(body, b, p, BD_Q)
        rs, rp = _rm(body, b, s), _rm(body, b, p)
        cw = _d3(body, b, s, BD_U) - _d3(body, b, p, BD_U)
        cw += rs @ _g3(sf, f, SF_JA) - rp @ _g3(sf, f, SF_JB)
        cp = rp.transpose() @ cw + cw
        th = _qlog(_qmul(_qconj(qp), qs))
    return cp, th


@ti.func
def _energy(b, nf, sf: ti.template(), si: ti.template(), body: ti.template()):
    """Kinetic plus elastic energy of env b (J)."""
    e = 0.0
    for f in range(nf):
        s = si[f, SI_SLICE]
        rr = _rm(body, b, s) + ti.Matrix.identity(ti.f32, 3)
        v = _d3(body, b, s, BD_V)
        wl = rr.transpose() @ _d3(body, b, s, BD_W)
        e += 0.5 * sf[f, SF_M] * v.dot(v) + 0.5 * wl.dot(_g33(sf, f, SF_I) @ wl)
        cp, th = _strain(b, f, sf, si, body)
        e += 0.5 * cp.dot(_kmul(sf, f, 0, cp)) + 0.5 * th.dot(_kmul(sf, f, 2, th))
    return e


@ti.func
def _fit(
    b,
    ns,
    ss: ti.template(),
    ssi: ti.template(),
    sp: ti.template(),
    px: ti.template(),
    body: ti.template(),
):
    """Every slice's pose and velocity from its particles (see qgmg.sim.layout)."""
    for s in range(ns):
        if ssi[s, 1]:
            _s3(body, b, s, BD_U, ti.Vector([0.0, 0.0, 0.0]))
            _set_q(body, b, s, ti.Vector([1.0, 0.0, 0.0, 0.0]))
            _s3(body, b, s, BD_V, ti.Vector([0.0, 0.0, 0.0]))
            _s3(body, b, s, BD_W, ti.Vector([0.0, 0.0, 0.0]))
        else:
            lo, hi = ssi[s, 0], ssi[s + 1, 0]
            inv_n = 1.0 / (hi - lo)
            dbar = ti.Vector([0.0, 0.0, 0.0])
            vbar = ti.Vector([0.0, 0.0, 0.0])
            for i in range(lo, hi):
                dbar += _d3(px, b, i, PX_X) - _g3(sp, i, SP_REST)
                vbar += _d3(px, b, i, PX_V)
            dbar *= inv_n
            vbar *= inv_n
            dm = ti.Matrix.zero(ti.f32, 3, 2)
            for i in range(lo, hi):
                rel = _d3(px, b, i, PX_X) - _g3(sp, i, SP_REST) - dbar
                dm += rel.outer_product(ti.Vector([sp[i, SP_W], sp[i, SP_W + 1]]))
            q = ti.Vector([1.0, 0.0, 0.0, 0.0])
            still = 1
            for r in ti.static(range(3)):
                for c in ti.static(range(2)):
                    if dm[r, c] != 0.0:
                        still = 0
            if not still:
                fr = _g33(ss, s, SS_FRAME)
                m = ti.Matrix.zero(ti.f32, 3, 2)
                for r in ti.static(range(3)):
                    for c in ti.static(range(2)):
                        m[r, c] = fr[r, c] + dm[r, c]
                a = m.transpose() @ m
                det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
                sq = ti.sqrt(ti.max(det, 0.0))
                tt = ti.sqrt(ti.max(a[0, 0] + a[1, 1] + 2 * sq, 0.0))
                p00, p11, p01 = a[0, 0] + sq, a[1, 1] + sq, a[0, 1]
                k = tt / (p00 * p11 - p01 * p01)
                inv = ti.Matrix([[p11 * k, -p01 * k], [-p01 * k, p00 * k]])
                uu = m @ inv
                u1 = ti.Vector([uu[0, 0], uu[1, 0], uu[2, 0]])
                u2 = ti.Vector([uu[0, 1], uu[1, 1], uu[2, 1]])
                full = ti.Matrix.cols([u1, u2, u1.cross(u2)])
                q = _from_matrix(full @ fr.transpose())
            rm = _rme(q)
            rr = rm + ti.Matrix.identity(ti.f32, 3)
            mean = _g3(ss, s, SS_MEAN)
            mom = ti.Vector([0.0, 0.0, 0.0])
            for i in range(lo, hi):
                r = rr @ (_g3(sp, i, SP_OFF) - mean)
                mom += r.cross(_d3(px, b, i, PX_V) - vbar)
            w = rr @ (_g33(ss, s, SS_IINV) @ (rr.transpose() @ mom))
            _s3(body, b, s, BD_U, dbar - rm @ mean)
            _set_q(body, b, s, q)
            _s3(body, b, s, BD_W, w)
            _s3(body, b, s, BD_V, vbar - w.cross(rr @ mean))


@ti.func
def _factor(
    b,
    nf,
    fp: ti.template(),
    sf: ti.template(),
    si: ti.template(),
    body: ti.template(),
    mats: ti.template(),
):
    """Assemble the Gauss-Newton matrix at the current pose and factor it leaves first, as
    H = L L^T over the tree: mats[., ., 0] = L_f^-1 of the eliminated diagonal block
    D_f = L_f L_f^T, mats[., ., 1] = X_f = L_f^-1 H[f, parent] (so L's block below L_f is X_f^T).
    Cholesky factors, not inverses: a third fewer operations, in the step's costliest loop."""
    h = fp[P_H]
    h2 = h * h
    c = 1.0 + fp[P_BH]
    eye = ti.Matrix.identity(ti.f32, 3)
    zero3 = ti.Matrix.zero(ti.f32, 3, 3)
    for f in range(nf):
        rs = _rm(body, b, si[f, SI_SLICE]) + eye
        iw = rs @ _g33(sf, f, SF_I) @ rs.transpose() / h2
        _lower(mats, b, f, _blocks(eye * (sf[f, SF_M] / h2), zero3, zero3, iw), 0)
    for k in range(nf):
        f = nf - 1 - k
        p = si[f, SI_PAR]
        pf = si[f, SI_PF]
        o = ti.Matrix.zero(ti.f32, 6, 6)  # H[f, parent]
        if p >= 0:
            s = si[f, SI_SLICE]
            qs, qp = _d4(body, b, s, BD_Q), _d4(body, b, p, BD_Q)
            rs = _rm(body, b, s) + eye
            rp = _rm(body, b, p) + eye
            # kp = Rp K_pos Rp^T; kr = T^T K_rot T with T = (1 - [th]x / 2) Rp^T, the relative
            # rotation th to first order (enough for the matrix). Both from the axial form
            # (see _kmul): T^T T = (1 + |th|^2 / 4) - phi phi^T / 4 with phi = Rp th, and
            # T^T t = Rp (t + th x t / 2).
            ax = _g3(sf, f, SF_AX)
            k0, k1 = c * sf[f, SF_K], c * sf[f, SF_K + 1]
            k2, k3 = c * sf[f, SF_K + 2], c * sf[f, SF_K + 3]
            aw = rp @ ax
            kp = k0 * eye + (k1 - k0) * aw.outer_product(aw)
            dq = _qmul(_qconj(qp), qs)
            th = 2.0 * ti.Vector([dq[1], dq[2], dq[3]])
            if dq[0] < 0:
                th = -th
            phi = rp @ th
            gt = rp @ (ax + 0.5 * th.cross(ax))
            kr = k2 * ((1.0 + 0.25 * th.dot(th)) * eye - 0.25 * phi.outer_product(phi))
            kr += (k3 - k2) * gt.outer_product(gt)
            ca = _cross_m(rs @ _g3(sf, f, SF_JA))
            cb = _cross_m(rp @ _g3(sf, f, SF_JB))
            ka, kb = kp @ ca, kp @ cb
            # positional rows: child J = [I, -[A]x], parent J = [-I, [B]x]; the diagonal blocks
            # are symmetric and only their lower triangles are kept (the compiler drops the rest)
            _lower(mats, b, f, _blocks(kp, -ka, ca @ kp, kr - ca @ ka), 1)
            if pf >= 0:
                _lower(mats, b, pf, _blocks(kp, -kb, cb @ kp, kr - cb @ kb), 1)
                o = _blocks(-kp, kb, -(ca @ kp), ca @ kb - kr)
        li = _chol_inv(mats[b, f, 0])
        _lower(mats, b, f, li, 0)
        if pf >= 0:
            x = ti.Matrix.zero(ti.f32, 6, 6)
            for r in ti.static(range(6)):
                for cc in ti.static(range(6)):
                    acc = 0.0
                    for m in ti.static(range(r + 1)):
                        acc += li[r, m] * o[m, cc]
                    x[r, cc] = acc
            mats[b, f, 1] = x
            # D_p -= H[f, p]^T D_f^-1 H[f, p] = X^T X
            _lower(mats, b, pf, -(x.transpose() @ x), 1)


@ti.func
def _gradient(
    b,
    nf,
    fp: ti.template(),
    sf: ti.template(),
    si: ti.template(),
    body: ti.template(),
    fs: ti.template(),
    vecs: ti.template(),
):
    """The substep's energy gradient (world-frame force and torque residuals) into vecs[., ., 0]."""
    h = fp[P_H]
    h2 = h * h
    bh = fp[P_BH]
    eye = ti.Matrix.identity(ti.f32, 3)
    for f in range(nf):
        s = si[f, SI_SLICE]
        q = _d4(body, b, s, BD_Q)
        rs = _rm(body, b, s) + eye
        iw = rs @ _g33(sf, f, SF_I) @ rs.transpose()
        gx = (sf[f, SF_M] / h2) * (_d3(body, b, s, BD_U) - _d3(fs, b, f, FS_UT))
        gt = iw @ _qlog(_qmul(q, _qconj(_d4(fs, b, f, FS_QT)))) / h2
        vecs[b, f, 0] = _v6(gx, gt)
    for f in range(nf):
        p = si[f, SI_PAR]
        if p >= 0:
            s = si[f, SI_SLICE]
            cp, th = _strain(b, f, sf, si, body)
            rs = _rm(body, b, s) + eye
            rp = _rm(body, b, p) + eye
            fw = rp @ _kmul(sf, f, 0, cp + bh * (cp - _d3(fs, b, f, FS_C0)))
            cw = rp @ cp
            tau = _kmul(sf, f, 2, th + bh * (th - _d3(fs, b, f, FS_T0)))
            tw = rp @ (tau + 0.5 * th.cross(tau))
            arm_a = rs @ _g3(sf, f, SF_JA)
            arm_b = rp @ _g3(sf, f, SF_JB)
            vecs[b, f, 0] += _v6(fw, arm_a.cross(fw) + tw)
            pf = si[f, SI_PF]
            if pf >= 0:
                vecs[b, pf, 0] += _v6(-fw, -arm_b.cross(fw) + fw.cross(cw) - tw)
