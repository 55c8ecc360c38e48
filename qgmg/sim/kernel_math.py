"""Small Taichi math for the world's kernels: quaternions and rotations, and the 6x6 linear
algebra of the tree solve (Cholesky inverse, triangular products, blocks, lower triangles).

Written for the kernels (``@ti.func``, inlined at compile time); ``qgmg.sim.rotations`` holds
the numpy twins the layout uses, written the same way so both round alike.
"""

import taichi as ti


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
