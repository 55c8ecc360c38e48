"""Every number of qgmg in one typed, frozen config tree.

The defaults are the paper's numbers (preset ``paper``). ``local`` scales the paper down so the
whole pipeline finishes on 2 CPU cores in minutes; ``tiny`` is for tests. Same code, all three.

A field's allowed range lives in its metadata (``num(default, lo, hi)``); ``validate`` checks every
field, and ``override`` parses ``section.key=value`` strings against the field's declared type.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qgmg.errors import QgmgError


class ConfigError(QgmgError, ValueError):
    """A config key is unknown, or a value has the wrong type or is out of its allowed range."""


def num(default: float | int, lo: float | None = None, hi: float | None = None, **kw: Any):
    """A numeric field with an inclusive allowed range [lo, hi] (None = unbounded)."""
    return field(default=default, metadata={"range": (lo, hi), **kw})


def choice(default: str, *options: str):
    """A string field restricted to ``options``."""
    return field(default=default, metadata={"choices": options})


# --------------------------------------------------------------------------------------------
# Sections. Each issue owns one section; comments say where a number comes from.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TreeConfig:
    """Procedural tree: skeleton -> particles -> K segments (paper: 1317 particles, 8 regions)."""

    seed: int = num(0, 0, 2**31 - 1)
    n_particles: int = num(1317, 50, 100_000)  # target count; the sampler spacing is tuned to it
    n_segments: int = num(8, 2, 64)  # K, the length of omega
    height: float = num(1.6, 0.2, 10.0)  # metres, base to top of the trunk
    trunk_radius: float = num(0.06, 0.005, 0.5)  # metres at the base
    branch_levels: int = num(2, 1, 4)  # recursion depth of branching off the trunk
    branches_per_level: int = num(3, 1, 8)
    branch_angle_deg: float = num(45.0, 5.0, 85.0)  # mean angle between parent and child
    angle_jitter_deg: float = num(10.0, 0.0, 45.0)  # std of the branch angle
    taper: float = num(0.6, 0.1, 1.0)  # child radius / parent radius at the fork
    tip_ratio: float = num(0.3, 0.05, 1.0)  # radius at a branch's tip / at its base
    length_ratio: float = num(0.5, 0.1, 1.5)  # child length / parent length (lowest forks longer)
    length_jitter: float = num(0.2, 0.0, 0.9)  # +- relative randomisation of branch lengths
    trunk_fork_lo: float = num(0.3, 0.05, 0.95)  # main branches fork in this fraction of trunk
    trunk_fork_hi: float = num(0.75, 0.05, 0.95)
    trunk_lean_deg: float = num(5.0, 0.0, 30.0)  # largest lean of the trunk from vertical
    curvature: float = num(0.25, 0.0, 5.0)  # random bending of branch axes (rad / sqrt(m))
    up_pull: float = num(0.4, 0.0, 10.0)  # branches bend toward vertical (1/m)
    skeleton_step: float = num(0.01, 1e-3, 0.5)  # metres between skeleton polyline points
    ring_fill: float = num(0.35, 0.0, 1.0)  # ring j of a slice exists while j*h <= r + fill*h
    thin_radius: float = num(0.7, 0.1, 1.0)  # a slice with no ring: a triangle at this * r,
    thin_min: float = num(0.35, 0.0, 1.0)  # ... but at least this * h from the axis
    edge_radius: float = num(1.6, 1.0, 4.0)  # tree.edges join particles within this * h
    count_tolerance: float = num(0.1, 0.0, 1.0)  # allowed relative miss of n_particles
    pin_height: float = num(0.05, 0.0, 1.0)  # metres of trunk pinned (at least two slices)


@dataclass(frozen=True)
class SimConfig:
    """Tree physics (elastic rods of wood, qgmg.sim.world) and the capsule end-effector."""

    dt: float = num(0.05, 1e-4, 1.0)  # seconds per control step
    # Implicit (backward Euler) substeps per control step, and Gauss-Newton iterations per
    # substep (each one direct solve over the whole tree). The first mode's frequency agrees
    # within 1% from 10 substeps (5 ms) and 1 iteration up, the minimum the figures hold at
    # (README "Physics"); numerical damping adds about pi f dt / substeps to the damping ratio
    # (0.013 at 25 substeps and 2 Hz).
    substeps: int = num(25, 1, 1000)
    solver_iterations: int = num(1, 1, 64)
    # Step-length control: an iteration's step is scaled down, for the whole env, so no body
    # turns more than this (rad). Ordinary motion turns bodies ~1e-3 rad per iteration and is
    # never touched; a violent release (a trunk pushed 20 cm near its base stores kJ) would
    # otherwise outrun the linearisation. An incomplete step only dissipates.
    max_turn: float = num(0.1, 1e-3, 3.0)
    gravity: float = num(-9.81, -50.0, 0.0)  # m/s^2 along z; the rest pose is its equilibrium
    # The rod's rigid pieces are this long (whole slices: round(segment_length / h), at least
    # one), so `local` and `paper` discretise the same rods alike whatever their particle count.
    segment_length: float = num(0.08, 0.001, 1.0)  # metres
    # The wood. A 1.6 m tree of 6 cm radius in green wood (E ~ 10 GPa) sways at tens of Hz and
    # barely bends under a push; the default is a sapling-like material (first mode of the
    # default tree ~2 Hz, trees of this height sway at 0.5-4 Hz). Shear modulus: wood's
    # longitudinal G is ~E/14 (USDA Wood Handbook, ch. 5). Density: green wood, ~half water.
    youngs_modulus: float = num(8.0e7, 1e3, 1e12)  # Pa
    shear_modulus: float = num(5.7e6, 1e2, 1e12)  # Pa
    density: float = num(1000.0, 1.0, 1e5)  # kg/m^3
    # Rayleigh damping: modal damping ratio zeta(w) = mass_damping / (2 w) + stiffness_damping
    # * w / 2 at angular frequency w. The defaults give zeta ~0.08 at the first mode (2 Hz);
    # measured trees: ~0.03-0.2 (Moore & Maguire 2004, Trees 18:195).
    mass_damping: float = num(1.0, 0.0, 1000.0)  # 1/s, drag on every body's velocity
    stiffness_damping: float = num(0.006, 0.0, 10.0)  # s, on every joint's strain rate
    # Contact: the capsule pushes each body's piece of branch (a cylinder around the axis from
    # joint to joint, as wide as its particles reach) out along the normal, one way and
    # frictionless, by projected Gauss-Seidel over the contacts with the whole tree's
    # compliance. An overlap a step starts with (a capsule placed into the tree) is pushed out
    # at most depenetration_speed instead of in one substep.
    contact_iterations: int = num(6, 1, 200)  # Gauss-Seidel sweeps per iteration
    max_contacts: int = num(32, 1, 1024)  # bodies in contact per env at once (more are ignored)
    depenetration_speed: float = num(0.5, 0.0, 100.0)  # m/s
    capsule_radius: float = num(0.05, 0.005, 1.0)  # metres (paper: a large cylindrical effector)
    capsule_half_length: float = num(0.15, 0.0, 2.0)  # metres, half the axis segment
    capsule_axis: str = choice("x", "x", "y", "z")  # fixed orientation of the capsule's axis
    capsule_clearance: float = num(0.05, 0.0, 5.0)  # metres from the tree at the default reset
    max_action: float = num(0.02, 1e-4, 1.0)  # metres per control step, per axis clip
    # Velocity frames a state keeps (each particle's and the end-effector's last commands; paper:
    # 5); the graph's vertex features are these frames.
    velocity_history: int = num(5, 1, 32)
    # Blow-up detection (sticky per env, with a reason): non-finite values, a body point faster
    # than unstable_speed in any substep, or mechanical energy growing in one control step by
    # more than unstable_energy_gain times (energy at its start + work done on the tree) +
    # unstable_energy_floor. Contact squeeze never trips these; a diverging solve does. 50 m/s:
    # a 20 cm push just above the base tilts the whole tree and whips its twigs at ~20 m/s.
    unstable_speed: float = num(50.0, 0.1, 1e4)  # m/s
    unstable_energy_gain: float = num(1.0, 0.0, 1e6)
    unstable_energy_floor: float = num(0.01, 0.0, 1e6)  # J
    arch: str = choice("cpu", "cpu", "cuda", "gpu")
    threads: int = num(2, 1, 256)
    # The env loop is padded to this many (mostly idle) items: Taichi's CPU backend runs a
    # shorter parallel loop on one thread.
    parallel_items: int = num(2048, 1, 1_000_000)


@dataclass(frozen=True)
class GraphConfig:
    """BuildGraph(s, omega): vertices, k-NN edges, end-effector contact edges."""

    n_full_vertices: int = num(227, 8, 100_000)  # vertices at omega = 1^K (paper: 1317 -> 227)
    knn_k: int = num(4, 1, 64)  # first k of the k-NN grown until connected
    contact_radius: float = num(0.12, 0.0, 5.0)  # metres: effector-to-vertex edges within this
    # The velocity frames per vertex feature are the state's: sim.velocity_history.


@dataclass(frozen=True)
class ModelConfig:
    """Encode-Process-Decode GNN core (paper: 3-layer MLPs of 128, 10 message-passing steps)."""

    latent: int = num(128, 4, 4096)
    mp_steps: int = num(10, 1, 64)
    mlp_layers: int = num(3, 1, 8)
    # Random-walk noise on the input velocity history in training (std of the newest frame, metres
    # per control step; learning-to-simulate). Small next to typical per-step velocities (~2 mm).
    noise_std: float = num(3e-5, 0.0, 1.0)
    # Inference network in bfloat16 (weights cast once; ~2.7x at paper size with AMX) where the
    # hardware runs bf16 natively (AMX, AVX512-BF16, CUDA); float32 on other CPUs, where bf16 is
    # emulated and measured 18x slower (``qgmg.models.dynamics.native_bf16``).
    bf16: bool = True
    # Inference chunk, in full-resolution graphs per forward (smaller graphs get proportionally
    # more): big enough to amortise per-op overhead, small enough for the edge tensors to stay in
    # cache (paper size, bf16, 1 thread: 16 -> 418 ms per 64 graphs, 8 -> 510, 32 -> 464).
    chunk_graphs: int = num(16, 1, 4096)
    norm_eps: float = num(1e-8, 0.0, 1.0)  # floor of normalisation stds (constant features)
    # A global latent per graph updated from the mean node latent at every processor step: the
    # physics spreads a push over the whole tree within one control step, beyond mp_steps hops.
    global_update: bool = True


@dataclass(frozen=True)
class InteractionsConfig:
    """Random interaction data (s_t, a_t, s_t+1, omega) for dynamics training."""

    n_interactions: int = num(600_000, 1, 10**9)  # paper: 600K
    steps_per_trajectory: int = num(40, 1, 10_000)
    shard_size: int = num(2_000, 1, 10**7)  # interactions per Zarr shard
    # The pushes themselves: push.interactions.


@dataclass(frozen=True)
class TrainConfig:
    """Dynamics-model trainer."""

    lr: float = num(1e-4, 1e-7, 1.0)
    batch_graphs: int = num(16, 1, 4096)
    max_epochs: int = num(100, 1, 100_000)
    patience: int = num(5, 1, 1000)  # epochs without validation improvement before stopping
    val_frac: float = num(0.1, 0.0, 0.9)
    rollout_steps: int = num(10, 1, 1000)  # steps in the held-out rollout figure and metric
    lr_final_frac: float = num(0.1, 0.0, 1.0)  # cosine decay of lr to this fraction at max_epochs
    # Per-vertex loss on normalised accelerations: "l2" squared error (learning-to-simulate), or
    # "norm" the Euclidean error itself, which matches the mean vertex error the model is judged
    # by and is not dominated by the few vertices under the capsule (heavy-tailed accelerations).
    loss: str = choice("norm", "norm", "l2")
    min_improvement: float = num(0.0, 0.0, 1.0)  # relative val-loss drop that counts as a new best
    grad_clip: float = num(1.0, 0.0, 1e6)  # global gradient-norm clip; 0 = off
    stats_samples: int = num(2_000, 1, 10**7)  # training samples the normalisation stats use
    val_max_samples: int = num(4_000, 1, 10**7)  # validation samples scored each epoch at most
    eval_rollouts: int = num(64, 1, 10**6)  # held-out rollouts in the final error metrics
    # Samples of one ω that a minibatch takes together (1: a plain shuffle). Every sample's loss
    # needs the network on its graph's rest twin too; samples of one ω share it, so groups of 4
    # cut a batch's rows from 2 graphs per sample to 1.25.
    omega_group: int = num(1, 1, 4096)


@dataclass(frozen=True)
class PlanConfig:
    """Task cost, planning cost and MPPI (paper's MPPI table)."""

    delta: float = num(0.01, 0.0, 1.0)  # metres: a particle 'moves' past this (eq. 1)
    horizon: int = num(32, 1, 1000)
    samples: int = num(64, 1, 100_000)
    replan_every: int = num(4, 1, 1000)  # T_replan
    gamma: float = num(0.95, 1e-3, 1.0)  # trajectory cost sum_t gamma^(t-H) c_plan (paper)
    iters_first: int = num(5, 1, 100)
    iters_after: int = num(3, 1, 100)
    noise_var: float = num(3.6e-5, 0.0, 1.0)  # variance of the displacement noise (m^2)
    # MPPI lambda. With cost_scale=range it is relative to the samples' cost spread (c_plan sums
    # over vertices, so its scale changes ~28x between full and minimal graphs; the paper gives
    # no lambda): 0.1 weighs the worst sample e^-10 against the best.
    temperature: float = num(0.1, 1e-12, 1e6)
    cost_scale: str = choice("range", "range", "none")
    warm_fill: str = choice("zero", "zero", "repeat")  # the tail of a shifted plan (warm start)
    # The sampler after iCEM (qgmg.planning.mppi); all off, MPPI as the paper writes it. beta:
    # noise power ~ 1/f^beta along the horizon (0 white); elites: best samples carried into the
    # next iteration and replan; decay: the noise std of a plan's i-th iteration is std*decay^i.
    noise_beta: float = num(0.0, 0.0, 4.0)
    elites: int = num(0, 0, 100_000)
    noise_decay: float = num(1.0, 1e-3, 1.0)
    resample_omega: bool = False  # with a model generator: resample omega at every replan
    episode_steps: int = num(80, 1, 10_000)  # closed-loop steps per episode
    # The self-contained query of `qgmg show-episode` and the planning tests: a push of
    # demo_push_steps actions (the push itself: push.demo).
    demo_push_steps: int = num(40, 1, 10_000)


@dataclass(frozen=True)
class QueriesConfig:
    """Planning queries: random 80-step pushes cut at T_window in [24, 72] (paper)."""

    # Three streams of trajectories, each drawn from its own seeds (``qgmg.queries.STREAMS``), so
    # no count moves a query from one to another: training (labelled, trains both models),
    # validation (for tuning; ``benchmarks.fresh_queries`` draws it, no run stores it) and test
    # (read only by the evaluation). Paper: 5500 queries of 1100 trajectories, a tenth held out.
    n_train_trajectories: int = num(990, 1, 10**7)
    n_val_trajectories: int = num(110, 1, 10**7)
    n_test_trajectories: int = num(110, 1, 10**7)
    queries_per_trajectory: int = num(5, 1, 100)  # paper: 5500 queries
    trajectory_steps: int = num(80, 2, 10_000)
    t_window_min: int = num(24, 1, 10_000)
    t_window_max: int = num(72, 1, 10_000)
    # The pushes the queries are cut from: push.queries.
    # Query class: the segments whose mean particle displacement s1 -> sG exceeds this
    # fraction of the largest segment's.
    class_frac: float = num(0.5, 0.0, 1.0)


@dataclass(frozen=True)
class PushConfig:
    """One kind of random push (qgmg.sim.push.sample_push): a free target particle and a
    direction; the capsule starts a gap (m, surface to target) behind the target, clear of the
    tree and above the ground, approaches, then pushes on (turned by up to turn_deg) at a drawn
    pace, may back off, and every step may be jittered. A range with min = max draws nothing."""

    gap_min: float = num(0.01, 0.0, 1.0)
    gap_max: float = num(0.08, 0.0, 1.0)
    clearance: float = num(0.005, 0.0, 1.0)  # m: every particle this far outside the capsule
    max_tries: int = num(200, 1, 100_000)  # target/direction draws for a clear start
    across_axis: bool = False  # the direction is perpendicular to the capsule's axis
    end_above_ground: bool = False  # the path's end above the ground too, not only its start
    # Approach: cover the gap at this fraction of sim.max_action per step (at least one step, at
    # most half of them); 0 = no approach, the push itself closes the gap.
    approach_speed: float = num(1.0, 0.0, 1.0)
    turn_deg: float = num(0.0, 0.0, 90.0)  # the push turns from the approach by up to this
    # The push's pace: "speed" U(speed_min, speed_max) of sim.max_action per step, or "depth"
    # U(depth_min, depth_max) metres spread over the push's steps (at most max_action a step).
    pace: str = choice("speed", "speed", "depth")
    speed_min: float = num(0.5, 0.0, 1.0)
    speed_max: float = num(0.5, 0.0, 1.0)
    depth_min: float = num(0.05, 0.0, 10.0)
    depth_max: float = num(0.3, 0.0, 10.0)
    # With this probability the capsule backs off, from a random step no earlier than
    # release_after_min of the steps, at a random fraction of the push's speed.
    release_prob: float = num(0.0, 0.0, 1.0)
    release_after_min: float = num(0.4, 0.0, 1.0)
    noise: float = num(0.0, 0.0, 1.0)  # Gaussian jitter of every step (m, per axis)


def _push(**values: Any) -> Any:
    return field(default_factory=lambda: PushConfig(**values))


@dataclass(frozen=True)
class PushesConfig:
    """The random pushes of the three samplers, one PushConfig each (push.queries.gap_min=...)."""

    # Dynamics training data (qgmg.interactions). Push speed 0.1-1 of max_action (2-20 mm per
    # step): MPPI's plans move 10-26 mm per step (max_action per axis, plus noise), so the data
    # must reach that far (with 0.5 at most the model was queried well outside what it saw;
    # whipping branches drop 15% of such pushes as unstable, against 12% at 0.5). Half the pushes
    # back off so the data shows branches swinging back (what MPC sees after it releases one);
    # the jitter is MPPI's: its samples are noisy around their mean (plan.noise_var = 3.6e-5 m^2,
    # std 6 mm), so the model must see such.
    interactions: PushConfig = _push(
        gap_min=0.005,
        gap_max=0.08,
        clearance=0.003,
        approach_speed=0.5,
        turn_deg=45.0,
        pace="speed",
        speed_min=0.1,
        speed_max=1.0,
        release_prob=0.5,
        release_after_min=0.4,
        noise=0.004,
    )
    # Planning queries (qgmg.queries, the paper's "Planning query generation"): a push depth past
    # the target spread over the rest of the trajectory, so every cut-off sees a different goal,
    # and a path that ends above the ground. A particle closer than half the smallest gap makes
    # the start unclear.
    queries: PushConfig = _push(
        gap_min=0.01,
        gap_max=0.08,
        clearance=0.005,
        approach_speed=1.0,
        turn_deg=30.0,
        pace="depth",
        depth_min=0.05,
        depth_max=0.3,
        end_above_ground=True,
    )
    # The self-contained query of `qgmg show-episode` and the planning tests: a straight push
    # across the capsule's axis (its side pushes) at half the action bound, from 2 cm off.
    demo: PushConfig = _push(
        gap_min=0.02,
        gap_max=0.02,
        clearance=0.0,
        approach_speed=0.0,
        turn_deg=0.0,
        pace="speed",
        speed_min=0.5,
        speed_max=0.5,
        across_axis=True,
    )


@dataclass(frozen=True)
class Stage1Config:
    """CMA-ES on dynamics accuracy (paper: lambda = 20, mean 0.7, w_dyn = 0.005)."""

    popsize: int = num(20, 2, 10_000)
    mean0: float = num(0.7, 0.0, 1.0)
    sigma0: float = num(0.3, 1e-6, 10.0)
    w_dyn: float = num(0.005, 0.0, 100.0)
    max_generations: int = num(30, 1, 100_000)
    threshold: float = num(0.5, 0.0, 1.0)  # continuous omega >= threshold -> full resolution
    # Hold the segment the capsule starts nearest at full resolution in every candidate and in
    # the prior. Stage 1 scores open-loop accuracy at the trajectory's end, which a coarse
    # contact segment often barely changes, yet closed-loop MPC needs it to find the contact;
    # stage 2 can only remove segments, so a prior without it can never get it back (the label
    # audit found it lost in stage 1's prior for 33 of 122 local labels). Off in the paper's
    # procedure.
    keep_contact: bool = False
    # Graphs per forward in the population rollout; 0 = the whole population as one flat batch
    # (a generation's distinct omegas are at most popsize graphs, smaller than most chunks).
    batch_graphs: int = num(0, 0, 100_000)
    # Roll the population in bfloat16 where planning does (model.bf16). Off: stage 1 ranks
    # resolutions by small differences in open-loop accuracy, and bf16's rounding swamps them.
    # On 40 labelled queries of a local demo run (Zen 5, AVX512-BF16) bf16 priors matched the
    # float32 ones in 5%, kept 4.0 segments against 2.8, and their segments in the query's
    # class were at full resolution 1.41x as often as the others, against 2.41x in float32.
    bf16: bool = False


@dataclass(frozen=True)
class Stage2Config:
    """Algorithm 1: closed-loop simplification (the paper gives no values for these)."""

    # Stop after this many rejections in a row. One rejection can be MPPI's sampling luck, three
    # distinct rejected reductions are evidence that none fits; it also caps the wasted tail at
    # three MPC episodes per query (each is minutes at paper size).
    i_grace: int = num(3, 1, 1000)
    # Stage 1 already dropped the segments the dynamics do not need, so the rest probably matter:
    # start by removing at most 2 at a time, never fewer than 1 (a single-segment step is always
    # possible until omega is all zero), never more than 4 (K/2 at K = 8: larger jumps nearly
    # always fail and skip the intermediate resolutions the dataset is meant to find).
    k_max0: int = num(2, 1, 64)
    k_max_min: int = num(1, 1, 64)
    k_max_max: int = num(4, 1, 64)
    # Metres of task cost above the best seen: the paper's reported gap between the generated
    # models and the full-resolution one is about 0.006 m, i.e. the sub-optimality it accepts.
    eps_tol: float = num(0.006, 0.0, 10.0)
    max_iterations: int = num(30, 1, 100_000)  # MPC episodes per query at most
    # Draws tried to find a candidate not evaluated before (0 = the paper's plain draw): a repeat
    # costs a whole MPC episode and tells nothing new when the episode is deterministic.
    redraws: int = num(32, 0, 10_000)
    # R: closed-loop episodes per candidate, its cost their mean, with the same R MPPI seeds for
    # every candidate of a query (common random numbers). The paper runs one (Algorithm 1 as
    # written); one episode lets a reduction that got lucky on one noise draw pass.
    seeds: int = num(1, 1, 64)
    # A query is a label only if MPC at the prior ends progress_margin (m) below doing nothing:
    # where no plan beats standing still, every reduction "keeps" the cost and omega* -> 0. Off in
    # the paper's procedure, which labels every query.
    require_progress: bool = False
    progress_margin: float = num(0.002, 0.0, 10.0)


@dataclass(frozen=True)
class GeneratorConfig:
    """Diffusion model generator (paper: DDPM, cosine schedule, T = 100, batches of 64)."""

    diffusion_steps: int = num(100, 1, 10_000)
    # Reverse steps when sampling at planning time, spaced over the trained chain (Nichol &
    # Dhariwal's respacing); 0 = every one of diffusion_steps, as the paper samples.
    sample_steps: int = num(0, 0, 10_000)
    cosine_s: float = num(0.008, 0.0, 1.0)
    beta_max: float = num(0.999, 0.0, 1.0)
    batch: int = num(64, 1, 100_000)
    val_frac: float = num(0.1, 0.0, 0.9)
    latent: int = num(128, 4, 4096)
    mp_steps: int = num(10, 1, 64)
    mlp_layers: int = num(3, 1, 8)  # the shared core's MLP depth (paper: 3-layer MLPs)
    time_embed: int = num(32, 2, 1024)  # sinusoidal timestep embedding (the global input), even
    # Tree vertices each end-effector vertex of z_{1-G} is joined to: the nearest ones, so the
    # effector is in the graph even before it touches the tree (queries start clear of it).
    effector_k: int = num(8, 1, 4096)
    lr: float = num(1e-4, 1e-7, 1.0)
    grad_clip: float = num(1.0, 0.0, 1e6)  # global gradient-norm clip; 0 = off
    # Validate, keep and sample the exponential moving average of the weights, this decay per
    # optimiser step (``training.WeightAverage``); 0 = the last step's weights, as the paper.
    ema_decay: float = num(0.0, 0.0, 0.9999)
    max_epochs: int = num(200, 1, 100_000)
    patience: int = num(10, 1, 1000)  # epochs without a new best validation loss before stopping
    val_repeats: int = num(4, 1, 1000)  # fixed (t, ε) draws per held-out query in the val loss
    plot_every: int = num(10, 1, 100_000)  # epochs between loss-curve redraws (and at the end)
    # At planning time: omega is the per-segment majority of this many samples (ties go to full
    # resolution), drawn in one batch and counted as planning time; the paper draws one.
    votes: int = num(1, 1, 1000)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation on held-out queries (paper: 100)."""

    n_test: int = num(100, 1, 10**6)
    # Test queries whose episodes are planned alone: their planning times are the paper's (all of
    # MPPI and generator sampling, nothing shared). The rest run in lockstep for their costs.
    n_timed: int = num(100, 0, 10**6)
    bootstrap: int = num(2000, 10, 10**6)  # resamples for the 95% intervals
    # Resolution "matters" when minimal's cost is at least this multiple of full's (issue 9's bar).
    matters_ratio: float = num(1.5, 1.0, 100.0)
    # The report's gap over the harder queries: those whose do-nothing cost is above this
    # quantile of the test queries' (a criterion that reads no method's outcome).
    hard_quantile: float = num(0.5, 0.0, 0.99)
    class_samples: int = num(4, 1, 1000)  # generator samples per test query for Fig. 3
    class_queries: int = num(200, 1, 10**6)  # test queries sampled for Fig. 3, at most


@dataclass(frozen=True)
class RayConfig:
    """Orchestration: local mode by default, bounded in-flight fan-out."""

    num_cpus: int = num(2, 1, 100_000)
    cpus_per_worker: int = num(1, 1, 256)
    gpus_per_worker: float = num(0.0, 0.0, 8.0)
    max_in_flight: int = num(4, 1, 100_000)
    task_timeout_s: float = num(3600.0, 1.0, 10**6)
    max_retries: int = num(3, 0, 100)
    object_store_gib: float = num(1.0, 0.1, 1024.0)
    trajectories_per_task: int = num(4, 1, 4096)  # query trajectories rolled in one batched world
    interaction_batch: int = num(16, 1, 4096)  # envs of the world that collects interactions
    trainer_cpus: int = num(2, 1, 256)  # CPUs a trainer task asks for
    trainer_gpus: float = num(0.0, 0.0, 8.0)  # GPUs a trainer task asks for (cluster: 1)
    progress_every_s: float = num(5.0, 0.1, 3600.0)  # summary line period when not a terminal
    # Closed-loop episodes a worker plans side by side (lockstep: one world, one GNN call per MPPI
    # iteration over all of them). Results do not depend on it; throughput does.
    lockstep_episodes: int = num(16, 1, 4096)


@dataclass(frozen=True)
class StoreConfig:
    """Dataset store: Parquet and Zarr compression, Zarr chunking."""

    parquet_compression: str = choice("zstd", "zstd", "snappy", "gzip", "none")
    parquet_level: int = num(3, 1, 22)  # zstd/gzip level; snappy and none ignore it
    zarr_level: int = num(3, 1, 22)  # zstd level of every Zarr chunk
    chunk_bytes: int = num(1 << 20, 1 << 12, 1 << 30)  # target uncompressed bytes per Zarr chunk
    # A run's lock on an object store is a file kept fresh by its holder (on a local disk the
    # kernel's flock needs neither): rewritten this often, and judged abandoned this long after
    # its last beat (several beats, so a slow store does not cost a live driver its lock).
    lock_heartbeat_s: float = num(10.0, 0.1, 3600.0)
    lock_stale_s: float = num(60.0, 1.0, 86400.0)


@dataclass(frozen=True)
class Config:
    """The whole configuration of a run."""

    preset: str = choice("paper", "paper", "local", "local-large", "tiny", "custom")
    seed: int = num(0, 0, 2**31 - 1)
    tree: TreeConfig = field(default_factory=TreeConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    interactions: InteractionsConfig = field(default_factory=InteractionsConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    queries: QueriesConfig = field(default_factory=QueriesConfig)
    push: PushesConfig = field(default_factory=PushesConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    ray: RayConfig = field(default_factory=RayConfig)
    store: StoreConfig = field(default_factory=StoreConfig)


# --------------------------------------------------------------------------------------------
# Presets: differences from the paper, as dotted overrides (so a reader sees what was scaled).
# --------------------------------------------------------------------------------------------

# 2 CPU cores, whole pipeline in minutes: a smaller tree and net, fewer and shorter episodes.
_LOCAL: dict[str, Any] = {
    "tree.n_particles": 600,
    # 20% of the particles, as the paper's 227 of 1317. Full/minimal forward time is bounded
    # by the graph-size ratio (121 vs 9 nodes) and the per-op overhead of tiny graphs: ~9x
    # here; even 200 vertices gave only ~12x, at +50% cost for every full-resolution step.
    "graph.n_full_vertices": 120,
    "model.latent": 48,
    "model.mp_steps": 3,
    # Many short pushes beat few long ones: 600 trajectories of 20 steps (~20 s per core).
    # Model accuracy is what makes resolution matter: the data and epochs are the demo's
    # largest share of time (8K samples and 8 epochs left the full model barely better
    # than the minimal one at planning).
    "interactions.n_interactions": 12_000,
    "interactions.steps_per_trajectory": 20,
    "interactions.shard_size": 1_000,
    # Samples of one ω share their rest twin (train.omega_group): 4 per ω cut an epoch from
    # ~33 s to ~24 s; with lr 1.5e-3, 12 epochs reach the validation loss 14 epochs at
    # 3e-3 did (0.505 against 0.507 on one dataset), in half the CPU time.
    "train.max_epochs": 12,
    "train.lr": 1.5e-3,
    "train.batch_graphs": 32,
    "train.omega_group": 4,
    "train.patience": 3,
    # Planning dominates the demo's time: a shorter horizon and 20-step episodes toward goals
    # 10-20 pushes away keep each stage-2 query to a few seconds of MPC per episode.
    "plan.horizon": 8,
    "plan.episode_steps": 20,
    # The iCEM-style sampler (colored noise, elites, decaying noise) with 16 samples x (3 + 4 x 1)
    # iterations: 112 rollouts per episode instead of white MPPI's 32 x (4 + 4 x 2) = 384, at no
    # higher closed-loop cost (validation stream, 98 queries, trained GNN: 27.4 mm against
    # 29.8; white MPPI at 112 rollouts: 34.6 mm). ``benchmarks.planning --sweep`` has the curve.
    "plan.samples": 16,
    "plan.iters_first": 3,
    "plan.iters_after": 1,
    "plan.noise_beta": 2.0,
    "plan.elites": 2,
    "plan.noise_decay": 0.8,
    "plan.demo_push_steps": 16,
    # 99 training trajectories give ~198 queries, ~80% of them feasible labels; 50 test and
    # 50 validation trajectories give 100 queries each (the paper's test count).
    "queries.n_train_trajectories": 99,
    "queries.n_val_trajectories": 50,
    "queries.n_test_trajectories": 50,
    "queries.queries_per_trajectory": 2,
    "queries.trajectory_steps": 24,
    "queries.t_window_min": 10,
    "queries.t_window_max": 20,
    # MPPI's samples reach ~2 cm in an 8-step horizon: a capsule that starts farther from
    # the tree than that cannot find contact at all, whatever the model.
    "push.queries.gap_min": 0.005,
    "push.queries.gap_max": 0.03,
    "push.queries.clearance": 0.0025,  # half the smallest gap, as in the paper preset
    # Goals a 20-step local episode can reach: 30 cm pushes (the paper's, over 80 steps) moved
    # the whole tree ~25 cm, which every method missed alike.
    "push.queries.depth_max": 0.2,
    "stage1.max_generations": 6,
    # Every label's prior holds the segment the capsule starts beside (docs/departures.md;
    # the label audit, on training queries, found it lost in 33 of 122 local priors).
    "stage1.keep_contact": True,
    "stage2.max_iterations": 4,
    "stage2.i_grace": 2,
    # The paper's 0.006 m is about a third of a local query's do-nothing cost (~0.02 m):
    # it would accept resolutions that barely improve on standing still.
    "stage2.eps_tol": 0.003,
    # Queries where MPC at the prior does not beat doing nothing are no labels (ω* would
    # slide to zeros on them): stored as infeasible, left out of the generator's data.
    "stage2.require_progress": True,
    "generator.latent": 48,
    "generator.mp_steps": 3,
    "generator.lr": 1e-3,
    # ~1 s per epoch on ~140 labels (it stopped early at epoch 45, best at 25); with ~45
    # labels 40 epochs stopped at the cap with the validation loss still falling.
    "generator.max_epochs": 150,
    "generator.batch": 16,  # ~125 training labels: 8 steps per epoch
    "generator.patience": 20,
    # Keep and sample the weights' moving average: the last step's weights swung between
    # epochs from 2.8 full segments per sample to 1.2 (labels: 1.7). Validation figures in
    # docs/departures.md (a draw from before the streams were split, never a test query).
    "generator.ema_decay": 0.99,
    # Sampling time is planning time: 50 denoising steps take half of the paper's 100, and
    # planning samples 10 of them, respaced (~40 ms a sample instead of 320 ms; on training
    # queries, not validation ones: full-resolution segments 1.31 per sample against 1.47).
    "generator.diffusion_steps": 50,
    "generator.sample_steps": 10,
    "eval.n_test": 100,
    # Planning times from 30 test queries per method planned alone (the minimum);
    # the costs from all 100, planned in lockstep.
    "eval.n_timed": 30,
    "eval.bootstrap": 1000,
}

_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "paper": {},
    "local": _LOCAL,
    # The local tree, models and budgets with three times the training labels (the generator's
    # learning curve asked for ~450 to match ``contact``); ``make demo`` stays the quick one.
    # 290 trajectories gave 578 queries, 442 labels (76% feasible) in 35 min on 2 Zen 2 cores;
    # 305 make ~465 labels in ~37 min.
    "local-large": {**_LOCAL, "queries.n_train_trajectories": 305},
    # Tests: everything as small as still meaningful.
    "tiny": {
        "tree.n_particles": 250,
        "tree.branch_levels": 1,
        "sim.substeps": 10,
        "graph.n_full_vertices": 48,
        "model.latent": 16,
        "model.mp_steps": 2,
        "model.chunk_graphs": 64,
        "interactions.n_interactions": 200,
        "interactions.steps_per_trajectory": 10,
        "interactions.shard_size": 100,
        "train.max_epochs": 3,
        "train.lr": 1e-3,
        "train.rollout_steps": 3,
        "plan.horizon": 4,
        "plan.samples": 8,
        "plan.episode_steps": 8,
        "plan.iters_first": 2,
        "plan.iters_after": 1,
        "plan.demo_push_steps": 6,
        "queries.n_train_trajectories": 1,
        "queries.n_val_trajectories": 1,
        "queries.n_test_trajectories": 1,
        "queries.queries_per_trajectory": 2,
        "queries.trajectory_steps": 12,
        "queries.t_window_min": 4,
        "queries.t_window_max": 10,
        "stage1.popsize": 6,
        "stage1.max_generations": 3,
        "stage2.max_iterations": 3,
        "stage2.i_grace": 1,
        "generator.diffusion_steps": 20,
        "generator.sample_steps": 10,
        "generator.latent": 16,
        "generator.mp_steps": 2,
        "generator.max_epochs": 3,
        "generator.batch": 8,
        "eval.n_test": 2,
        "eval.bootstrap": 100,
    },
}

PRESETS: tuple[str, ...] = tuple(_PRESET_OVERRIDES)

# Keys that moved to the one push section: old key -> (new key, scale) pairs. A config file or
# checkpoint written before is read in the new keys (``from_dict``); an override that names an
# old key is told where it went (``_lookup``).
_MOVED: dict[str, tuple[tuple[str, float | None], ...]] = {
    **{
        f"interactions.{old}": ((f"push.interactions.{new}", None),)
        for old, new in (
            ("start_gap_min", "gap_min"),
            ("start_gap_max", "gap_max"),
            ("start_clearance", "clearance"),
            ("max_start_tries", "max_tries"),
            ("approach_speed", "approach_speed"),
            ("push_speed_min", "speed_min"),
            ("push_speed_max", "speed_max"),
            ("push_turn_deg", "turn_deg"),
            ("release_prob", "release_prob"),
            ("release_after_min", "release_after_min"),
            ("action_noise", "noise"),
        )
    },
    **{
        f"queries.{old}": ((f"push.queries.{new}", None),)
        for old, new in (
            ("start_clearance_max", "gap_max"),
            ("approach_speed", "approach_speed"),
            ("push_distance_min", "depth_min"),
            ("push_distance_max", "depth_max"),
            ("push_turn_deg", "turn_deg"),
            ("max_start_tries", "max_tries"),
        )
    },
    # The queries' clear-start margin was half their smallest gap.
    "queries.start_clearance_min": (
        ("push.queries.gap_min", None),
        ("push.queries.clearance", 0.5),
    ),
    "plan.demo_clearance": (("push.demo.gap_min", None), ("push.demo.gap_max", None)),
    "plan.demo_push_speed": (("push.demo.speed_min", None), ("push.demo.speed_max", None)),
    # The graph's features are the state's velocity history: the sim's key is the one.
    "graph.velocity_history": (("sim.velocity_history", None),),
}


# Keys that are gone without a new place: old key -> why. A config file or checkpoint that
# holds one is read without it (``from_dict``); an override that names one is told why.
_GONE: dict[str, str] = {
    "generator.keep_contact": "the evaluation runs the paper's `generator` and the hybrid "
    "`generator+contact` (the sample plus the segment nearest the capsule) side by side",
}
# The one-range split of old runs: their counts are kept as the streams' (queries.test_frac held
# out the last ceil(test_frac * n) of queries.n_trajectories).
_SPLIT_KEYS = ("queries.n_trajectories", "queries.test_frac")


def _moved_hint(old: str) -> str:
    """What to set instead of a key that moved."""
    parts = []
    for new, scale in _MOVED[old]:
        parts.append(new if scale is None else f"{new} (it was {scale} times {old})")
    return f"set {' and '.join(parts)} instead"


def _migrate(data: dict[str, Any]) -> dict[str, Any]:
    """``from_dict`` data with every moved key in its new place (a copy; the rest untouched).

    A moved key given beside its new key with another value is a ConfigError.
    """
    out = dict(data)
    for old in _GONE:
        sec, key = old.split(".")
        if isinstance(out.get(sec), dict) and key in out[sec]:
            out[sec] = {k: v for k, v in out[sec].items() if k != key}
    out = _migrate_split(out)
    for old, targets in _MOVED.items():
        sec, key = old.split(".")
        if not isinstance(out.get(sec), dict) or key not in out[sec]:
            continue
        out[sec] = {k: v for k, v in out[sec].items() if k != key}
        value = data[sec][key]
        for new, scale in targets:
            moved = value if scale is None or isinstance(value, bool) else scale * value
            _put(out, new, moved, f"{old}={value!r}")
    return out


def _migrate_split(data: dict[str, Any]) -> dict[str, Any]:
    """Old ``queries.n_trajectories``/``test_frac`` as the training and test streams' counts."""
    q = data.get("queries")
    if not isinstance(q, dict) or not ({"n_trajectories", "test_frac"} & set(q)):
        return data
    n = q.get("n_trajectories", QueriesConfig.n_train_trajectories)
    frac = q.get("test_frac", 0.1)
    if not isinstance(n, int) or isinstance(frac, bool) or not isinstance(frac, (int, float)):
        raise ConfigError(
            f"queries.n_trajectories={n!r}, queries.test_frac={frac!r}: expected an integer and "
            "a number (set queries.n_train_trajectories and n_test_trajectories instead)"
        )
    n_test = min(max(n - 1, 1), max(1, math.ceil(frac * n)))
    rest = {k: v for k, v in q.items() if k not in ("n_trajectories", "test_frac")}
    return {
        **data,
        "queries": {
            "n_train_trajectories": max(1, n - n_test),
            "n_test_trajectories": n_test,
            **rest,
        },
    }


def _put(data: dict[str, Any], key: str, value: Any, was: str) -> None:
    """Set dotted ``key`` in nested ``data``, copying the objects on the way."""
    *path, name = key.split(".")
    node = data
    for part in path:
        child = node.get(part, {})
        if not isinstance(child, dict):
            return  # a section that is not an object: from_dict names it
        node[part] = node = dict(child)
    if name in node and node[name] != value:
        raise ConfigError(f"{was} (an earlier name of {key}) and {key}={node[name]!r} disagree")
    node[name] = value


# The fields of Config that are sections (objects of keys), not single values like seed.
_SECTIONS = frozenset(
    f.name for f in dataclasses.fields(Config) if f.default_factory is not dataclasses.MISSING
)


def preset(name: str, overrides: list[str] | dict[str, Any] | None = None) -> Config:
    """The named preset (``paper`` | ``local`` | ``tiny``), with optional dotted overrides."""
    if name not in _PRESET_OVERRIDES:
        raise ConfigError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    cfg = _apply(Config(preset=name), _PRESET_OVERRIDES[name])
    if overrides:
        cfg = override(cfg, overrides)
    return cfg


def override(cfg: Config, overrides: list[str] | dict[str, Any]) -> Config:
    """Apply ``["sim.substeps=30", ...]`` (parsed by field type) or a {dotted: value} dict."""
    if isinstance(overrides, dict):
        return _apply(cfg, overrides)
    pairs: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        key, raw = item.split("=", 1)
        pairs[key.strip()] = _parse(cfg, key.strip(), raw.strip())
    return _apply(cfg, pairs)


def to_dict(cfg: Config) -> dict[str, Any]:
    """A plain JSON-able dict of the config."""
    return dataclasses.asdict(cfg)


def dumps(cfg: Config) -> str:
    """The config as indented JSON."""
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def from_dict(data: dict[str, Any], base: str = "paper") -> Config:
    """Rebuild and validate a config from ``to_dict`` output (or a hand-written part of one).

    The values start from the preset the data names in ``preset`` (else from ``base``), and the
    data's own values replace that preset's: a full ``to_dict`` output comes back exactly, and
    ``{"preset": "tiny", "sim": {"substeps": 30}}`` is the tiny preset with 30 substeps.
    ``custom`` starts from the paper's values. Unknown keys and misplaced values are errors.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"expected an object of config sections, got {type(data).__name__}")
    flat: dict[str, Any] = {}
    for key, value in _migrate(data).items():
        if key in _SECTIONS:
            _flatten(getattr(Config(), key), key, value, flat)
        elif isinstance(value, dict):
            _lookup(Config(), key)  # an unknown key: its error lists the sections
            raise ConfigError(f"{key}={value!r}: {key} is a single value, not an object")
        else:
            flat[key] = value
    name = flat.pop("preset", base)
    return _apply(_base(name), {"preset": name, **flat})


def load(path: str | Path, base: str = "paper") -> Config:
    """Load a config JSON file written by ``save`` (or by hand; see ``from_dict``)."""
    try:
        text = Path(path).read_bytes()
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder; expected a config JSON file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it ({e.strerror or e})") from None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:  # json.loads decodes the bytes
        raise ConfigError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object of config sections")
    try:
        return from_dict(data, base)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def save(cfg: Config, path: str | Path) -> None:
    """Write the config as JSON."""
    Path(path).write_text(dumps(cfg) + "\n")


def validate(cfg: Config) -> Config:
    """Check every field's type and range and the fields that must agree; raise ConfigError
    naming the keys, else return cfg."""
    for sec_name, sec, f in _fields(cfg):
        key = f"{sec_name}.{f.name}" if sec_name else f.name
        _check(key, f, getattr(sec, f.name))
    _check_cross_fields(cfg)
    return cfg


def _check_cross_fields(cfg: Config) -> None:
    if cfg.queries.t_window_min > cfg.queries.t_window_max:
        raise ConfigError("queries.t_window_min must be <= queries.t_window_max")
    if cfg.queries.t_window_max > cfg.queries.trajectory_steps:
        raise ConfigError("queries.t_window_max must be <= queries.trajectory_steps")
    q = cfg.queries
    if q.queries_per_trajectory > q.t_window_max - q.t_window_min + 1:
        raise ConfigError(
            "queries.queries_per_trajectory must be <= the number of cut-offs "
            "t_window_max - t_window_min + 1 (each query of a trajectory has its own)"
        )
    if not cfg.stage2.k_max_min <= cfg.stage2.k_max0 <= cfg.stage2.k_max_max:
        raise ConfigError("stage2 needs k_max_min <= k_max0 <= k_max_max")
    if cfg.graph.n_full_vertices > cfg.tree.n_particles:
        raise ConfigError("graph.n_full_vertices must be <= tree.n_particles")
    for use in dataclasses.fields(cfg.push):
        push = getattr(cfg.push, use.name)
        for lo, hi in (
            ("gap_min", "gap_max"),
            ("speed_min", "speed_max"),
            ("depth_min", "depth_max"),
        ):
            if getattr(push, lo) > getattr(push, hi):
                raise ConfigError(f"push.{use.name}.{lo} must be <= push.{use.name}.{hi}")
    g = cfg.generator
    if g.sample_steps > g.diffusion_steps:
        raise ConfigError(
            f"generator.sample_steps={g.sample_steps} must be <= generator.diffusion_steps="
            f"{g.diffusion_steps} (sampling respaces the trained chain; 0 = every step)"
        )
    if cfg.plan.replan_every > cfg.plan.horizon:
        raise ConfigError(
            f"plan.replan_every={cfg.plan.replan_every} must be <= plan.horizon="
            f"{cfg.plan.horizon}: MPC executes that many steps of each plan"
        )
    if cfg.plan.elites >= cfg.plan.samples:
        raise ConfigError(
            f"plan.elites={cfg.plan.elites} must be < plan.samples={cfg.plan.samples}: sample 0 "
            "is the plan itself, the elites fill the next ones"
        )


# --------------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------------


def _fields(owner: Any, prefix: str = ""):
    """(dotted section name, section, field) of every single value, sections within sections too."""
    for f in dataclasses.fields(owner):
        value = getattr(owner, f.name)
        if dataclasses.is_dataclass(value):
            yield from _fields(value, f"{prefix}{f.name}.")
        else:
            yield prefix.rstrip("."), owner, f


def _flatten(default: Any, prefix: str, value: Any, flat: dict[str, Any]) -> None:
    """A section's object in ``from_dict`` data as dotted keys into ``flat`` (objects of its
    sub-sections too; any other value is left to ``_lookup`` and ``_check`` to judge)."""
    if not isinstance(value, dict):
        raise ConfigError(f"{prefix}={value!r}: {prefix} is a section; expected an object")
    for sub, v in value.items():
        inner = getattr(default, sub, None) if isinstance(sub, str) else None
        if dataclasses.is_dataclass(inner):
            _flatten(inner, f"{prefix}.{sub}", v, flat)
        else:
            flat[f"{prefix}.{sub}"] = v


def _field_type(owner: Any, f: dataclasses.Field) -> type:
    hints = typing.get_type_hints(type(owner))
    return hints[f.name]


def _lookup(cfg: Config, key: str) -> tuple[Any, dataclasses.Field]:
    """The section (or the Config) holding ``key`` and its field; ConfigError if there is none."""
    parts = key.split(".")
    owner: Any = cfg
    for i, part in enumerate(parts):
        here = ".".join(parts[: i + 1])
        fields = {f.name: f for f in dataclasses.fields(owner)}
        if part not in fields:
            if key in _MOVED:
                raise ConfigError(f"config key {key!r} is gone: {_moved_hint(key)}")
            if key in _GONE:
                raise ConfigError(f"config key {key!r} is gone: {_GONE[key]}")
            if key in _SPLIT_KEYS:
                raise ConfigError(
                    f"config key {key!r} is gone: queries come from three seed streams, each "
                    "with its own count: set queries.n_train_trajectories, "
                    "queries.n_val_trajectories and queries.n_test_trajectories instead"
                )
            if owner is cfg:
                known = ", ".join(sorted(fields))
                raise ConfigError(f"unknown config key {key!r}; sections are: {known}")
            where = ".".join(parts[:i])
            raise ConfigError(
                f"unknown config key {key!r}; {where} has: {', '.join(sorted(fields))}"
            )
        value = getattr(owner, part)
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(value):
                first = dataclasses.fields(value)[0].name
                raise ConfigError(
                    f"config key {key!r} is a section: set one of its keys, "
                    f"e.g. {here}.{first}=VALUE"
                )
            return owner, fields[part]
        if not dataclasses.is_dataclass(value):
            raise ConfigError(
                f"unknown config key {key!r}: {here} is a single value, not a section "
                f"({here}=VALUE)"
            )
        owner = value
    raise ConfigError(f"unknown config key {key!r}")  # not reached: the loop returns or raises


def _parse(cfg: Config, key: str, raw: str) -> Any:
    owner, f = _lookup(cfg, key)
    typ = _field_type(owner, f)
    try:
        if typ is bool:
            low = raw.lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if typ is int:
            return int(raw)
        if typ is float:
            return float(raw)
        return raw
    except ValueError:
        raise ConfigError(f"{key}={raw!r}: expected a value of type {typ.__name__}") from None


def _check(key: str, f: dataclasses.Field, value: Any) -> None:
    typ = f.type if isinstance(f.type, type) else None
    lo, hi = f.metadata.get("range", (None, None))
    choices = f.metadata.get("choices")
    if isinstance(value, bool) and (lo is not None or hi is not None):
        raise ConfigError(f"{key}={value!r}: expected a number in [{lo}, {hi}]")
    if isinstance(f.default, bool) and not isinstance(value, bool):
        raise ConfigError(f"{key}={value!r}: expected true or false")
    if isinstance(f.default, int) and not isinstance(f.default, bool):
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{key}={value!r}: expected an integer in [{lo}, {hi}]")
    if isinstance(f.default, float) and not isinstance(value, (int, float)):
        raise ConfigError(f"{key}={value!r}: expected a number in [{lo}, {hi}]")
    if isinstance(value, float) and math.isnan(value):  # NaN passes every comparison
        raise ConfigError(f"{key}=nan is not a number: expected a number in [{lo}, {hi}]")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{key}={value!r} is out of range: allowed [{lo}, {hi}]")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}={value!r}: expected one of {', '.join(choices)}")
    del typ


def _base(name: Any) -> Config:
    """The config a file's values start from: its named preset (``custom``: the paper's)."""
    if name == "custom":
        return Config(preset="custom")
    if not isinstance(name, str) or name not in _PRESET_OVERRIDES:
        choices = ", ".join((*PRESETS, "custom"))
        raise ConfigError(f"preset={name!r}: expected one of {choices}")
    return preset(name)


def _apply(cfg: Config, pairs: dict[str, Any]) -> Config:
    changes: dict[str, Any] = {}  # nested: {section: {sub-section: {key: value}}}
    for key, value in pairs.items():
        _, f = _lookup(cfg, key)
        *path, name = key.split(".")
        node = changes
        for part in path:
            node = node.setdefault(part, {})
        node[name] = _coerce(f, value)
    return validate(_replace(cfg, changes))


def _replace(owner: Any, changes: dict[str, Any]) -> Any:
    """``owner`` with ``changes`` applied, sections within sections replaced in turn."""
    return dataclasses.replace(
        owner,
        **{
            k: _replace(getattr(owner, k), v) if dataclasses.is_dataclass(getattr(owner, k)) else v
            for k, v in changes.items()
        },
    )


def _coerce(f: dataclasses.Field, value: Any) -> Any:
    # JSON and dict overrides write 1 for 1.0: a float field keeps a float.
    if isinstance(f.default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


DEFAULT_PRESET = "local"  # what a command runs without --preset: 2 CPU cores, minutes


def add_arguments(parser: Any) -> None:
    """Add ``--preset``, ``--config`` and repeatable ``--set section.key=value`` to a parser."""
    parser.add_argument(
        "--preset", default=None, choices=PRESETS, help=f"config preset (default: {DEFAULT_PRESET})"
    )
    parser.add_argument(
        "--config",
        default=None,
        help="a config JSON file: the preset it names (else --preset) with its values",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config value, e.g. --set sim.substeps=30 (repeatable)",
    )


def from_arguments(args: Any) -> Config:
    """The config named by parsed ``add_arguments`` options: ``--config`` (from the preset it
    names, else from ``--preset``; the two may not contradict), else ``--preset``, then
    ``--set``."""
    name = args.preset
    if args.config:
        cfg = load(args.config, base=name or DEFAULT_PRESET)
        if name is not None and cfg.preset != name:
            raise ConfigError(
                f"--preset {name} contradicts --config {args.config}, which holds preset "
                f"{cfg.preset!r}: give one of them"
            )
    else:
        cfg = preset(name or DEFAULT_PRESET)
    return override(cfg, args.overrides) if args.overrides else cfg


def section(name: str, values: dict[str, Any]) -> Any:
    """One config section (e.g. ``store``) from a {key: value} dict, every field checked as in
    ``validate``; ConfigError naming the key. Lets a layer check its own section alone."""
    default = getattr(Config(), name, None)
    if not dataclasses.is_dataclass(default):
        raise ConfigError(f"unknown config section {name!r}")
    return _section(default, name, values)


def _section(default: Any, name: str, values: Any) -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f"config section {name!r} must be an object, got {values!r}")
    names = {f.name: f for f in dataclasses.fields(default)}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"unknown config key {name}.{unknown[0]}; {name} has: {', '.join(names)}")
    changes = {}
    for k, v in values.items():
        inner = getattr(default, k)
        if dataclasses.is_dataclass(inner):
            changes[k] = _section(inner, f"{name}.{k}", v)
        else:
            changes[k] = _coerce(names[k], v)
    sec = dataclasses.replace(default, **changes)
    for f in dataclasses.fields(sec):
        if not dataclasses.is_dataclass(getattr(sec, f.name)):
            _check(f"{name}.{f.name}", f, getattr(sec, f.name))
    return sec
