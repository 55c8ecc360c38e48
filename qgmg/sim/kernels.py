"""The world's Taichi kernels, over packed ndarrays (see ``qgmg.sim.world`` for the physics).

Every array is a kernel argument, not a field, so each kernel compiles once per process (and is
kept in Taichi's offline cache) whatever the tree or batch: worlds of any shape share it. The
packing (offsets below) keeps the argument count, and so the launch cost, low. A control step is
one launch; each env runs serially inside it, so no atomics and bit-identical results for any
thread count and batch composition.
"""

import taichi as ti

V6 = ti.types.vector(6, ti.f32)
M6 = ti.types.matrix(6, 6, ti.f32)
F1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
F2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
F3 = ti.types.ndarray(dtype=ti.f32, ndim=3)
I1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
I2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
I3 = ti.types.ndarray(dtype=ti.i32, ndim=3)
VH = ti.types.ndarray(dtype=ti.math.vec3, ndim=3)  # (B, P, H) velocity history
VE = ti.types.ndarray(dtype=ti.math.vec3, ndim=2)  # (B, H + 1) capsule centre, then history
M6A = ti.types.ndarray(dtype=M6, ndim=3)
V6A2 = ti.types.ndarray(dtype=V6, ndim=2)
V6A3 = ti.types.ndarray(dtype=V6, ndim=3)

# static per free body (sf: F x N_SF floats, si: F x 3 ints)
# joint stiffness: axis, then positional across / along it, rotational across / along it
SF_M, SF_I, SF_JA, SF_JB, SF_AX, SF_K = 0, 1, 10, 13, 16, 19
SF_MID, SF_DIR, SF_HALF, SF_RC, SF_REACH, N_SF = 23, 26, 29, 30, 31, 32
SI_SLICE, SI_PAR, SI_PF = 0, 1, 2
# static per slice (ss: S x N_SS floats; ssi: (S + 1) x 2 ints: particle pointer, pinned)
SS_C, SS_FRAME, SS_MEAN, SS_IINV, N_SS = 0, 3, 12, 15, 24
# static per particle (sp: P x 8 floats; spi: P x 2 ints: slice, free)
SP_REST, SP_OFF, SP_W, N_SP = 0, 3, 6, 8
# particles (px: B x P x 9): position, velocity, position at the step's start
PX_X, PX_V, PX_S = 0, 3, 6
# bodies (body: B x S x 22): displacement from rest, rotation, velocity, angular velocity, and
# R - I of the rotation (kept with it: most of a step reads it)
BD_U, BD_Q, BD_V, BD_W, BD_RM, N_BD = 0, 3, 7, 10, 13, 22
# per free body and substep (fs: B x F x 22)
FS_U0, FS_Q0, FS_UT, FS_QT, FS_C0, FS_T0, FS_LAM, FS_PEN, N_FS = 0, 3, 7, 10, 14, 17, 20, 21, 22
# contacts (cf: B x C x 8): gap, new force, normal, lever (body frame)
CF_GAP, CF_DEL, CF_NRM, CF_LEV, N_CF = 0, 1, 2, 5, 8
# per env out (envf: B x 6): energy at start, end, work done; capsule force. envi: flag, contacts
# float parameters
(
    P_H,
    P_BH,
    P_DAMP,
    P_MARGIN,
    P_DEP,
    P_RAD,
    P_HL,
    P_AX,
    P_G,
    P_VMAX,
    P_EGAIN,
    P_EFLOOR,
    P_DT,
    P_TURN,
    N_FP,
) = (0, 1, 2, 3, 4, 5, 6, 7, 10, 11, 12, 13, 14, 15, 16)
# int parameters
I_B, I_P, I_S, I_F, I_C, I_H, I_SUB, I_IT, I_CIT, I_PAD, N_IP = range(11)


# --------------------------------------------------------------------------------------------
# packed access
# --------------------------------------------------------------------------------------------


@ti.func
def _g3(a: ti.template(), i, o):
    return ti.Vector([a[i, o], a[i, o + 1], a[i, o + 2]])


@ti.func
def _g33(a: ti.template(), i, o):
    return ti.Matrix(
        [
            [a[i, o], a[i, o + 1], a[i, o + 2]],
            [a[i, o + 3], a[i, o + 4], a[i, o + 5]],
            [a[i, o + 6], a[i, o + 7], a[i, o + 8]],
        ]
    )


@ti.func
def _d3(a: ti.template(), b, i, o):
    return ti.Vector([a[b, i, o], a[b, i, o + 1], a[b, i, o + 2]])


@ti.func
def _d4(a: ti.template(), b, i, o):
    return ti.Vector([a[b, i, o], a[b, i, o + 1], a[b, i, o + 2], a[b, i, o + 3]])


@ti.func
def _d33(a: ti.template(), b, i, o):
    return ti.Matrix(
        [
            [a[b, i, o], a[b, i, o + 1], a[b, i, o + 2]],
            [a[b, i, o + 3], a[b, i, o + 4], a[b, i, o + 5]],
            [a[b, i, o + 6], a[b, i, o + 7], a[b, i, o + 8]],
        ]
    )


@ti.func
def _s3(a: ti.template(), b, i, o, v):
    for k in ti.static(range(3)):
        a[b, i, o + k] = v[k]


@ti.func
def _s4(a: ti.template(), b, i, o, v):
    for k in ti.static(range(4)):
        a[b, i, o + k] = v[k]


# --------------------------------------------------------------------------------------------
# small math
# --------------------------------------------------------------------------------------------


@ti.func
def _qmul(a, b):
    return ti.Vector(
        [
            a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
        ]
    )


@ti.func
def _qconj(q):
    return ti.Vector([q[0], -q[1], -q[2], -q[3]])


@ti.func
def _rme(q):
    """R(q) - I, exactly zero at the identity."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ti.Matrix(
        [
            [-2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), -2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), -2 * (x * x + y * y)],
        ]
    )


@ti.func
def _qlog(q):
    """Rotation vector of q, the shorter way round."""
    w = q[0]
    v = ti.Vector([q[1], q[2], q[3]])
    if w < 0:
        w = -w
        v = -v
    s2 = v.dot(v)
    w2 = w * w
    # 2 atan(s / w) / s: its series to s^4 / w^4 where that is exact to float precision
    out = v * ((2.0 / w) * (1.0 - s2 / (3.0 * w2) + s2 * s2 / (5.0 * w2 * w2)))
    if s2 > 1e-3 * w2:
        s = ti.sqrt(s2)
        out = v * (2.0 * ti.atan2(s, w) / s)
    return out


@ti.func
def _qturn(q, th):
    """q turned by the small world-frame rotation vector th, normalised."""
    dq = ti.Vector([0.0, 0.5 * th[0], 0.5 * th[1], 0.5 * th[2]])
    return (q + _qmul(dq, q)).normalized()


@ti.func
def _cross_m(v):
    return ti.Matrix([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@ti.func
def _from_matrix(m):
    """Rotation matrix -> unit quaternion with w >= 0 (Shepperd's branches)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    q = ti.Vector([1.0, 0.0, 0.0, 0.0])
    if tr > 0:
        s = 2.0 * ti.sqrt(tr + 1.0)
        q = ti.Vector(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * ti.sqrt(ti.max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = ti.Vector(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * ti.sqrt(ti.max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        q = ti.Vector(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = 2.0 * ti.sqrt(ti.max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        q = ti.Vector(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    if q[0] < 0:
        q = -q
    return q.normalized()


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
def _chol_inv(m):
    """L^-1 for the Cholesky factor L (lower) of a symmetric positive definite 6x6 matrix m;
    lower triangular, its zeros are constants the compiler drops from every product below."""
    lo = ti.Matrix.zero(ti.f32, 6, 6)
    rd = ti.Vector.zero(ti.f32, 6)  # 1 / L[j, j]
    for j in ti.static(range(6)):
        s = m[j, j]
        for k in ti.static(range(j)):
            s -= lo[j, k] * lo[j, k]
        rd[j] = 1.0 / ti.sqrt(s)
        lo[j, j] = s * rd[j]
        for i in ti.static(range(j + 1, 6)):
            t = m[i, j]
            for k in ti.static(range(j)):
                t -= lo[i, k] * lo[j, k]
            lo[i, j] = t * rd[j]
    li = ti.Matrix.zero(ti.f32, 6, 6)
    for j in ti.static(range(6)):
        li[j, j] = rd[j]
        for i in ti.static(range(j + 1, 6)):
            t = 0.0
            for k in ti.static(range(j, i)):
                t -= lo[i, k] * li[k, j]
            li[i, j] = t * rd[i]
    return li


@ti.func
def _tri(li, v, transposed: ti.template()):
    """li @ v, or li^T @ v if ``transposed``, for a lower-triangular li (its upper zeros never
    read)."""
    out = ti.Vector.zero(ti.f32, 6)
    for i in ti.static(range(6)):
        acc = 0.0
        for k in ti.static(range(6)):
            if ti.static(transposed and k >= i):
                acc += li[k, i] * v[k]
            if ti.static(not transposed and k <= i):
                acc += li[i, k] * v[k]
        out[i] = acc
    return out


@ti.func
def _v6(a, b):
    return ti.Vector([a[0], a[1], a[2], b[0], b[1], b[2]])


@ti.func
def _top(v):
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _bot(v):
    return ti.Vector([v[3], v[4], v[5]])


@ti.func
def _blocks(xx, xt, tx, tt):
    """A 6x6 matrix from four 3x3 blocks."""
    m = ti.Matrix.zero(ti.f32, 6, 6)
    for i in ti.static(range(3)):
        for j in ti.static(range(3)):
            m[i, j] = xx[i, j]
            m[i, j + 3] = xt[i, j]
            m[i + 3, j] = tx[i, j]
            m[i + 3, j + 3] = tt[i, j]
    return m


@ti.func
def _lower(mats: ti.template(), b, f, m, add: ti.template()):
    """Store (add=0) or add (add=1) the lower triangle of m into mats[b, f, 0]: the diagonal
    blocks are symmetric, and nothing reads their upper triangles."""
    for r in ti.static(range(6)):
        for cc in ti.static(range(r + 1)):
            if ti.static(add):
                mats[b, f, 0][r, cc] += m[r, cc]
            else:
                mats[b, f, 0][r, cc] = m[r, cc]


# --------------------------------------------------------------------------------------------
# pieces of a step (one env b, serially)
# --------------------------------------------------------------------------------------------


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
