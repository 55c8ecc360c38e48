"""The packed-ndarray layout the world and its Taichi kernels share: argument types, the offset
of every field in each packed array, and the accessors that read and write 3- and 4-vectors and
3x3 matrices at those offsets.

Packing many small arrays into a few wide ones keeps the kernels' argument count, and so the
launch cost, low (``qgmg.sim.kernels``). The underscored accessors are the kernel modules'
internals (``kernel_math``, ``kernel_rods``, ``kernel_contact``, ``kernels``), not an API.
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
