"""The Taichi world: B trees of elastic wooden rods and B kinematic capsules, stepped together.

Physics. The tree is cut into rigid pieces of branch (bodies of a few slices, about
``segment_length`` long), each joined to its parent piece by an elastic joint with the stiffness
of the rod between them (``qgmg.sim.rods``: bending E I / l, so r^4 along the tree); particles
ride their piece rigidly (x = c + R q). A control step

1. fits every body's pose and velocity (linear and angular) to its particles (exact for rigid
   input; ``qgmg.sim.layout``), so no solver state outlives a step and ``set_state(get_state())``
   continues exactly;
2. takes ``substeps`` backward-Euler steps of h = dt / substeps. Each predicts the bodies
   (velocities decay by the mass damping, gravity acts as g - R g: the rest pose carries the
   prestress that balances gravity, so it is an exact equilibrium and a turned branch feels
   gravity turn), then minimises the step's energy

       1/(2 h^2) |x - x_pred|^2_M + sum_joints 1/2 C^T K C + (beta / h) dC^T K dC / 2

   over the poses by ``solver_iterations`` Gauss-Newton iterations. The matrix is assembled at
   the predicted pose and factored once per substep: the joints form a tree, so eliminating
   leaves first is exact in O(bodies) 6x6 blocks (Baraff 1996; Deul et al. 2018's direct solver
   for stiff rods). Stiffness is compliance in physical units, so the result does not depend on
   the substep or iteration count beyond their discretisation error (XPBD with a direct solve:
   Macklin et al. 2016, 2019). A step that would turn a body more than ``max_turn`` is
   shortened (violent releases only);
3. writes the particles from the bodies.

Contact: each body's piece of branch (a cylinder around its axis from joint to joint, as wide as
its particles reach) is kept outside the capsule, which moves linearly across the substeps and
only pushes (one way, frictionless). Per iteration the contacts' forces come from projected
Gauss-Seidel on their gaps after the elastic step, with the whole tree's compliance between them
(J H^-1 J^T through the factors: a contact's path to the root), then one tree solve applies both.
An overlap a step starts with leaves at ``depenetration_speed`` at most.

Instability (sticky until reset/set_state, with a reason per env, ``UNSTABLE_REASONS``):
non-finite values, a body point faster than ``unstable_speed``, or mechanical energy growing by
more than the configured share of what the capsule and gravity put in. Contact squeeze is not an
instability.

Each env runs its substeps serially inside one parallel-over-envs kernel launch per control step
(``qgmg.sim.kernels``): no atomics, no races, so results are bit-identical for any thread count
and batch composition.
"""

import math

import numpy as np
import taichi as ti

from qgmg.config import SimConfig
from qgmg.sim import kernels, packing
from qgmg.sim.capsule import AXES, axis_vector, capsule_distance
from qgmg.sim.layout import Layout, build_layout, contact_margin
from qgmg.sim.rods import Rods, build_rods
from qgmg.sim.state import State
from qgmg.sim.tree import Tree

UNSTABLE_REASONS = ("stable", "nonfinite", "speed", "energy")


# --------------------------------------------------------------------------------------------
# helpers used outside the kernels
# --------------------------------------------------------------------------------------------


def default_ee(tree: Tree, cfg: SimConfig) -> np.ndarray:
    """A capsule centre clear of the tree: beside it (-y, or -x for a y axis) at 60% height."""
    rest = tree.rest.astype(np.float64)
    z = 0.6 * rest[:, 2].max()
    side = 0 if cfg.capsule_axis == "y" else 1
    pos = np.zeros(3)
    pos[side] = rest[:, side].min() - cfg.capsule_radius - cfg.capsule_clearance
    pos[2] = z
    return pos.astype(np.float32)


def _branch_clearance(rods: Rods, centre: np.ndarray, cfg: SimConfig) -> float:
    """Smallest gap (m) between a capsule at ``centre`` and the tree's pieces of branch (each
    body's cylinder of its particles' reach, ``qgmg.sim.rods``)."""
    axis = axis_vector(cfg.capsule_axis)
    ends = rods.center[:, None, :] + rods.piece  # (N, 2, 3)
    # the distance from the capsule's axis segment to each piece, by dense sampling of the
    # piece (it is a few cm long): exact enough to place a capsule
    t = np.linspace(0.0, 1.0, 17)[:, None, None]
    pts = ends[None, :, 0] * (1 - t) + ends[None, :, 1] * t
    d = capsule_distance(pts, centre, axis, cfg.capsule_half_length).min(0)
    return float((d - cfg.capsule_radius - rods.contact_radius).min())


def approach(tree: Tree, cfg: SimConfig, particle: int, gap: float = 0.01):
    """A capsule start beside ``particle`` and a unit push direction that bends its branch.

    The direction is perpendicular to the capsule axis and to the branch there, so a push along
    it bends the branch instead of sliding along it; the capsule starts ``gap`` short of the
    branch's surface at the particle's slice, on whichever side leaves it clearer of the rest of
    the tree (upward on a tie), backed off along the direction until it touches no branch.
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
    rods = build_rods(tree, cfg)
    centre = tree.slice_center[s].astype(np.float64)
    surface = float(np.linalg.norm(tree.rest[tree.slice_of == s] - centre, axis=1).max())
    best = None
    for cand in (d, -d):
        start = centre - cand * (cfg.capsule_radius + surface + gap)
        clear = _branch_clearance(rods, start, cfg)
        if best is None or clear > best[0] + 1e-3:
            best = (clear, start, cand)
    clear, start, d = best
    for _ in range(200):  # 5 mm at a time, at most a metre
        if clear >= 0:
            break
        start = start - 0.005 * d
        clear = _branch_clearance(rods, start, cfg)
    return start.astype(np.float32), d.astype(np.float32)


# --------------------------------------------------------------------------------------------
# the world
# --------------------------------------------------------------------------------------------


def _pack(cols: list[np.ndarray], rows: int) -> np.ndarray:
    """Columns (rows, k_i) side by side as one float32 (rows, sum k_i) array."""
    return np.ascontiguousarray(
        np.concatenate([np.asarray(c, np.float32).reshape(rows, -1) for c in cols], axis=1)
    )


class World:
    """B independent trees with capsule end-effectors; see the module docstring for the physics."""

    def __init__(self, tree: Tree, cfg: SimConfig, batch: int):
        """B = ``batch`` copies of ``tree`` at rest. Taichi must be initialised by the caller
        (``qgmg.sim.runtime.init_taichi``); if it is not, it is initialised from ``cfg``."""
        if not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ValueError(f"World batch must be an integer >= 1, got {batch!r}")
        from qgmg.sim import runtime

        if runtime.initialised() is None:
            runtime.init_taichi(cfg.arch, cfg.threads)
        self.tree = tree
        self.cfg = cfg
        self.batch = int(batch)
        self.n_particles = tree.n_particles
        self.history = int(cfg.velocity_history)
        self.layout: Layout = build_layout(tree, cfg)
        lay = self.layout
        rods = lay.rods
        b, p, h = self.batch, self.n_particles, self.history
        s_n, f_n = rods.n_bodies, lay.n_free
        c_n, d_n = int(cfg.max_contacts), int(lay.depth)
        fi = lay.body_of_free
        self._fp = np.zeros(packing.N_FP, np.float32)
        self._fp[packing.P_H] = lay.h
        self._fp[packing.P_BH] = cfg.stiffness_damping / lay.h
        self._fp[packing.P_DAMP] = math.exp(-cfg.mass_damping * lay.h)
        self._fp[packing.P_MARGIN] = contact_margin(cfg)
        self._fp[packing.P_DEP] = cfg.depenetration_speed * lay.h
        self._fp[packing.P_RAD] = cfg.capsule_radius
        self._fp[packing.P_HL] = cfg.capsule_half_length
        self._fp[packing.P_AX : packing.P_AX + 3] = AXES[cfg.capsule_axis]
        self._fp[packing.P_G] = cfg.gravity
        self._fp[packing.P_VMAX] = cfg.unstable_speed
        self._fp[packing.P_EGAIN] = cfg.unstable_energy_gain
        self._fp[packing.P_EFLOOR] = cfg.unstable_energy_floor
        self._fp[packing.P_DT] = cfg.dt
        self._fp[packing.P_TURN] = cfg.max_turn
        self._ip = np.zeros(packing.N_IP, np.int32)
        self._ip[packing.I_B], self._ip[packing.I_P] = b, p
        self._ip[packing.I_S], self._ip[packing.I_F] = s_n, f_n
        self._ip[packing.I_C], self._ip[packing.I_H] = c_n, h
        self._ip[packing.I_SUB], self._ip[packing.I_IT] = cfg.substeps, cfg.solver_iterations
        self._ip[packing.I_CIT] = cfg.contact_iterations
        self._ip[packing.I_PAD] = max(1, -(-cfg.parallel_items // self.batch))
        # static data (read-only in the kernels)
        sf = _pack(
            [
                rods.mass[fi],
                rods.inertia[fi],
                rods.joint_child[fi],
                rods.joint_parent[fi],
                rods.joint_axis[fi],
                rods.k_axial[fi],
                lay.seg_mid,
                lay.seg_dir,
                lay.seg_half,
                rods.contact_radius[fi],
                lay.reach,
            ],
            f_n,
        )
        assert sf.shape[1] == packing.N_SF
        si = np.stack([fi, lay.parent, lay.parent_free], axis=1).astype(np.int32)
        ss = _pack([rods.center, lay.fit_frame, lay.fit_mean, lay.fit_inertia_inv], s_n)
        assert ss.shape[1] == packing.N_SS
        ssi = np.zeros((s_n + 1, 2), np.int32)
        ssi[:, 0] = lay.p_ptr
        ssi[:s_n, 1] = rods.pinned
        sp = _pack([lay.rest, lay.offset, lay.fit_w], p)
        spi = np.stack([lay.body_of, ~lay.pinned], axis=1).astype(np.int32)
        self._static = [self._nd(a) for a in (sf, si, ss, ssi, sp, spi)]
        # state and scratch
        self._px = ti.ndarray(ti.f32, shape=(b, p, 9))
        self._vh = ti.ndarray(ti.math.vec3, shape=(b, p, h))
        self._ee = ti.ndarray(ti.math.vec3, shape=(b, h + 1))
        self._envi = ti.ndarray(ti.i32, shape=(b, 2))
        self._envf = ti.ndarray(ti.f32, shape=(b, 6))
        scratch = [
            ti.ndarray(ti.f32, shape=(b, s_n, packing.N_BD)),
            ti.ndarray(ti.f32, shape=(b, f_n, packing.N_FS)),
            ti.ndarray(packing.M6, shape=(b, f_n, 2)),
            ti.ndarray(packing.V6, shape=(b, f_n, 3)),
            ti.ndarray(ti.i32, shape=(b, c_n, 2)),
            ti.ndarray(ti.f32, shape=(b, c_n, packing.N_CF)),
            ti.ndarray(packing.V6, shape=(b, c_n)),
            ti.ndarray(ti.f32, shape=(b, c_n, c_n)),
            ti.ndarray(ti.i32, shape=(b, c_n, d_n)),
            ti.ndarray(packing.V6, shape=(b, c_n, d_n)),
        ]
        self._args = [
            self._nd(self._fp),
            self._nd(self._ip),
            *self._static,
            self._px,
            self._vh,
            self._ee,
            self._envi,
            self._envf,
            *scratch,
        ]
        self._default_ee = default_ee(tree, cfg)
        self.reset()

    @staticmethod
    def _nd(a: np.ndarray):
        out = ti.ndarray(ti.i32 if a.dtype == np.int32 else ti.f32, shape=a.shape)
        out.from_numpy(a)
        return out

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
        kernels.step_kernel(np.ascontiguousarray(a), *self._args)
        return self.unstable()

    def get_state(self) -> State:
        """A copy of every env's state."""
        px = self._px.to_numpy()
        ee = self._ee.to_numpy()
        return State(
            pos=px[:, :, 0:3],
            vel=px[:, :, 3:6],
            ee_pos=ee[:, 0],
            ee_hist=ee[:, 1:],
            vel_hist=self._vh.to_numpy(),
        )

    def set_state(self, state: State) -> None:
        """Load ``state`` (batch must equal the world's); clears the unstable flags."""
        if not isinstance(state, State):
            raise ValueError(f"set_state expects a State, got {type(state).__name__}")
        b, p, h = self.batch, self.n_particles, self.history
        pos = self._check_array("state.pos", state.pos, (b, p, 3), finite=False)
        vel = self._check_array("state.vel", state.vel, (b, p, 3), finite=False)
        ee_pos = self._check_array("state.ee_pos", state.ee_pos, (b, 3))
        ee_hist = self._check_array("state.ee_hist", state.ee_hist, (b, h, 3))
        vel_hist = self._check_array("state.vel_hist", state.vel_hist, (b, p, h, 3), finite=False)
        px = np.zeros((b, p, 9), np.float32)
        px[:, :, 0:3], px[:, :, 3:6] = pos, vel
        self._px.from_numpy(px)
        self._ee.from_numpy(np.ascontiguousarray(np.concatenate([ee_pos[:, None], ee_hist], 1)))
        self._vh.from_numpy(np.ascontiguousarray(vel_hist))
        self._envi.from_numpy(np.zeros((b, 2), np.int32))
        kernels.check_kernel(self._args[1], self._px, self._envi)

    def unstable(self) -> np.ndarray:
        """(B,) bool: blown up (see ``unstable_reason``) since the last reset/set_state."""
        return self._envi.to_numpy()[:, 0] > 0

    def unstable_reason(self) -> np.ndarray:
        """(B,) int8 index into ``UNSTABLE_REASONS``: 0 stable, 1 non-finite values, 2 runaway
        speed, 3 energy growth; the first reason an env was flagged for."""
        return self._envi.to_numpy()[:, 0].astype(np.int8)

    def last_energy(self) -> np.ndarray:
        """(B, 3) mechanical energy at the start and end of the last step and the work the
        capsule and gravity did on the tree during it (J)."""
        return self._envf.to_numpy()[:, :3]

    def contact_force(self) -> np.ndarray:
        """(B, 3) the capsule's force on the tree in the last substep (N)."""
        return self._envf.to_numpy()[:, 3:6]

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
