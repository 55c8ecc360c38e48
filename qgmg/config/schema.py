"""The config tree: one frozen dataclass per section, every field with its default and range.

A field's comment says its meaning, (unit; source) where the source is ``paper`` (the paper's
number), ``measured`` (a figure of ours chose it) or ``chosen`` (a judgement or a literature
value, no measurement of ours), and links the reasoning in ``docs/decisions.md`` by anchor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from qgmg.config.fields import choice, num


@dataclass(frozen=True)
class TreeConfig:
    """Procedural tree: skeleton -> particles -> K segments (paper: 1317 particles, 8 regions)."""

    seed: int = num(0, 0, 2**31 - 1)  # seed of the tree's shape (integer; chosen)
    n_particles: int = num(1317, 50, 100_000)  # target particle count, spacing tuned to it (paper)
    n_segments: int = num(8, 2, 64)  # K, the length of omega (count; paper)
    height: float = num(1.6, 0.2, 10.0)  # base to top of the trunk (m; chosen)
    trunk_radius: float = num(0.06, 0.005, 0.5)  # trunk radius at the base (m; chosen)
    branch_levels: int = num(2, 1, 4)  # recursion depth of branching off the trunk (chosen)
    branches_per_level: int = num(3, 1, 8)  # child branches per parent (count; chosen)
    branch_angle_deg: float = num(45.0, 5.0, 85.0)  # mean parent-child angle (degrees; chosen)
    angle_jitter_deg: float = num(10.0, 0.0, 45.0)  # std of the branch angle (degrees; chosen)
    taper: float = num(0.6, 0.1, 1.0)  # child radius / parent radius at the fork (ratio; chosen)
    tip_ratio: float = num(0.3, 0.05, 1.0)  # a branch's tip radius / its base's (ratio; chosen)
    length_ratio: float = num(0.5, 0.1, 1.5)  # child length / parent length (ratio; chosen)
    length_jitter: float = num(0.2, 0.0, 0.9)  # +- relative spread of branch lengths (chosen)
    trunk_fork_lo: float = num(0.3, 0.05, 0.95)  # main forks from this trunk fraction (chosen)
    trunk_fork_hi: float = num(0.75, 0.05, 0.95)  # ... up to this fraction of it (chosen)
    trunk_lean_deg: float = num(5.0, 0.0, 30.0)  # largest lean from vertical (degrees; chosen)
    curvature: float = num(0.25, 0.0, 5.0)  # random bending of branch axes (rad/sqrt(m); chosen)
    up_pull: float = num(0.4, 0.0, 10.0)  # bending of branches toward vertical (1/m; chosen)
    skeleton_step: float = num(0.01, 1e-3, 0.5)  # spacing of skeleton polyline points (m; chosen)
    # ring j of a slice exists while j*h <= r + fill*h (fraction of the spacing h; chosen)
    ring_fill: float = num(0.35, 0.0, 1.0)
    thin_radius: float = num(0.7, 0.1, 1.0)  # a ringless slice: a triangle at this * r (chosen)
    thin_min: float = num(0.35, 0.0, 1.0)  # ... but at least this * h from the axis (chosen)
    edge_radius: float = num(1.6, 1.0, 4.0)  # tree.edges join particles within this * h (chosen)
    count_tolerance: float = num(0.1, 0.0, 1.0)  # allowed relative miss of n_particles (chosen)
    pin_height: float = num(0.05, 0.0, 1.0)  # trunk pinned, at least two slices (m; chosen)


@dataclass(frozen=True)
class SimConfig:
    """Tree physics (elastic rods of wood, qgmg.sim.world) and the capsule end-effector."""

    dt: float = num(0.05, 1e-4, 1.0)  # time per control step (s; chosen)
    # implicit (backward Euler) substeps per control step (count; measured) decisions.md#sim-steps
    substeps: int = num(25, 1, 1000)
    # Gauss-Newton iterations (direct solves) per substep (count; measured) decisions.md#sim-steps
    solver_iterations: int = num(1, 1, 64)
    # largest turn of a body per iteration (rad; chosen) decisions.md#sim-max-turn
    max_turn: float = num(0.1, 1e-3, 3.0)
    gravity: float = num(-9.81, -50.0, 0.0)  # along z; rest pose in equilibrium (m/s^2; chosen)
    # rigid-piece length, whole slices, at least one (m; chosen) decisions.md#sim-segment-length
    segment_length: float = num(0.08, 0.001, 1.0)
    # Young's modulus, a sapling-like wood (Pa; chosen) decisions.md#sim-wood
    youngs_modulus: float = num(8.0e7, 1e3, 1e12)
    # shear modulus, wood's longitudinal G ~ E/14 (Pa; chosen) decisions.md#sim-wood
    shear_modulus: float = num(5.7e6, 1e2, 1e12)
    density: float = num(1000.0, 1.0, 1e5)  # green wood's (kg/m^3; chosen) decisions.md#sim-wood
    # Rayleigh drag on velocities (1/s; chosen) decisions.md#sim-damping
    mass_damping: float = num(1.0, 0.0, 1000.0)
    # Rayleigh damping of strain rates (s; chosen) decisions.md#sim-damping
    stiffness_damping: float = num(0.006, 0.0, 10.0)
    # Gauss-Seidel sweeps per iteration (count; chosen) decisions.md#sim-contact
    contact_iterations: int = num(6, 1, 200)
    # bodies in contact per env, more are ignored (count; chosen) decisions.md#sim-contact
    max_contacts: int = num(32, 1, 1024)
    # push-out speed of an overlap a step starts with (m/s; chosen) decisions.md#sim-contact
    depenetration_speed: float = num(0.5, 0.0, 100.0)
    capsule_radius: float = num(
        0.05, 0.005, 1.0
    )  # capsule radius (m; chosen: paper's big cylinder)
    capsule_half_length: float = num(0.15, 0.0, 2.0)  # half the capsule's axis (m; chosen)
    capsule_axis: str = choice("x", "x", "y", "z")  # the capsule axis' fixed direction (chosen)
    capsule_clearance: float = num(0.05, 0.0, 5.0)  # gap to the tree at reset (m; chosen)
    max_action: float = num(0.02, 1e-4, 1.0)  # per-axis clip of a control step (m; chosen)
    # velocity frames a state keeps, the graph's vertex features (count; paper: 5)
    velocity_history: int = num(5, 1, 32)
    # a body point faster than this in a substep: blow-up (m/s; chosen) decisions.md#sim-blow-up
    unstable_speed: float = num(50.0, 0.1, 1e4)
    # blow-up: energy gain > this * (start + work) + floor (ratio; chosen) decisions.md#sim-blow-up
    unstable_energy_gain: float = num(1.0, 0.0, 1e6)
    # the energy floor of the blow-up test (J; chosen) decisions.md#sim-blow-up
    unstable_energy_floor: float = num(0.01, 0.0, 1e6)
    arch: str = choice("cpu", "cpu", "cuda", "gpu")  # Taichi backend (chosen)
    threads: int = num(2, 1, 256)  # Taichi CPU threads (count; chosen)
    # the env loop padded to this many items (count; chosen) decisions.md#sim-parallel-items
    parallel_items: int = num(2048, 1, 1_000_000)


@dataclass(frozen=True)
class GraphConfig:
    """BuildGraph(s, omega): vertices, k-NN edges, end-effector contact edges."""

    n_full_vertices: int = num(227, 8, 100_000)  # vertices at omega = 1^K (paper: 1317 -> 227)
    knn_k: int = num(4, 1, 64)  # first k of the k-NN, grown until connected (count; chosen)
    contact_radius: float = num(0.12, 0.0, 5.0)  # effector-vertex edges within this (m; chosen)
    # The velocity frames per vertex feature are the state's: sim.velocity_history.


@dataclass(frozen=True)
class ModelConfig:
    """Encode-Process-Decode GNN core (paper: 3-layer MLPs of 128, 10 message-passing steps)."""

    latent: int = num(128, 4, 4096)  # width of every latent and MLP (paper)
    mp_steps: int = num(10, 1, 64)  # message-passing steps (paper)
    mlp_layers: int = num(3, 1, 8)  # layers of every MLP (paper)
    # training noise on the newest velocity frame (m per step; chosen) decisions.md#model-noise
    noise_std: float = num(3e-5, 0.0, 1.0)
    # inference in bfloat16 where the hardware runs it natively (measured) decisions.md#model-bf16
    bf16: bool = True
    # inference chunk, full-resolution graphs per forward (count; measured) decisions.md#model-chunk
    chunk_graphs: int = num(16, 1, 4096)
    norm_eps: float = num(1e-8, 0.0, 1.0)  # floor of normalisation stds (chosen)
    # a global latent per graph (chosen) decisions.md#model-global-update
    global_update: bool = True


@dataclass(frozen=True)
class InteractionsConfig:
    """Random interaction data (s_t, a_t, s_t+1, omega) for dynamics training."""

    n_interactions: int = num(600_000, 1, 10**9)  # interactions collected (count; paper: 600K)
    steps_per_trajectory: int = num(40, 1, 10_000)  # steps of one random push (count; chosen)
    shard_size: int = num(2_000, 1, 10**7)  # interactions per Zarr shard (count; chosen)
    # The pushes themselves: push.interactions.


@dataclass(frozen=True)
class TrainConfig:
    """Dynamics-model trainer."""

    lr: float = num(1e-4, 1e-7, 1.0)  # Adam learning rate (chosen)
    batch_graphs: int = num(16, 1, 4096)  # samples per minibatch (count; chosen)
    max_epochs: int = num(100, 1, 100_000)  # epochs at most (count; chosen)
    patience: int = num(5, 1, 1000)  # epochs without validation improvement, then stop (chosen)
    val_frac: float = num(0.1, 0.0, 0.9)  # trajectories held out for validation (chosen)
    rollout_steps: int = num(10, 1, 1000)  # steps of the held-out rollout figure (chosen)
    lr_final_frac: float = num(0.1, 0.0, 1.0)  # cosine decay of lr to this at max_epochs (chosen)
    loss: str = choice("norm", "norm", "l2")  # per-vertex loss (chosen) decisions.md#train-loss
    min_improvement: float = num(0.0, 0.0, 1.0)  # val-loss drop that is a new best (chosen)
    grad_clip: float = num(1.0, 0.0, 1e6)  # global gradient-norm clip; 0 = off (chosen)
    stats_samples: int = num(2_000, 1, 10**7)  # samples of the normalisation stats (chosen)
    val_max_samples: int = num(4_000, 1, 10**7)  # validation samples per epoch at most (chosen)
    eval_rollouts: int = num(64, 1, 10**6)  # held-out rollouts of the final metrics (chosen)
    # samples of one omega per batch, 1 = shuffle (count; chosen) decisions.md#train-omega-group
    omega_group: int = num(1, 1, 4096)


@dataclass(frozen=True)
class PlanConfig:
    """Task cost, planning cost and MPPI (paper's MPPI table)."""

    delta: float = num(0.01, 0.0, 1.0)  # a particle 'moves' past this, eq. 1 (m; chosen)
    horizon: int = num(32, 1, 1000)  # MPPI horizon H (steps; paper)
    samples: int = num(64, 1, 100_000)  # MPPI samples per iteration (count; paper)
    replan_every: int = num(4, 1, 1000)  # T_replan (steps; paper)
    gamma: float = num(0.95, 1e-3, 1.0)  # trajectory cost sum_t gamma^(t-H) c_plan (paper)
    iters_first: int = num(5, 1, 100)  # MPPI iterations of the first plan (count; paper)
    iters_after: int = num(3, 1, 100)  # MPPI iterations of every replan (count; paper)
    noise_var: float = num(3.6e-5, 0.0, 1.0)  # variance of the displacement noise (m^2; paper)
    # MPPI lambda, of the samples' cost spread (chosen) decisions.md#plan-temperature
    temperature: float = num(0.1, 1e-12, 1e6)
    # what lambda is relative to: the cost range or 1 (chosen) decisions.md#plan-temperature
    cost_scale: str = choice("range", "range", "none")
    warm_fill: str = choice("zero", "zero", "repeat")  # tail of a shifted plan (warm start; chosen)
    # noise power ~ 1/f^beta along the horizon (paper: 0, white) decisions.md#plan-sampler
    noise_beta: float = num(0.0, 0.0, 4.0)
    # best samples carried to the next iteration (count; paper: 0) decisions.md#plan-sampler
    elites: int = num(0, 0, 100_000)
    # noise std of iteration i is std*decay^i (paper: 1, none) decisions.md#plan-sampler
    noise_decay: float = num(1.0, 1e-3, 1.0)
    resample_omega: bool = False  # a model generator resamples omega every replan (chosen)
    episode_steps: int = num(80, 1, 10_000)  # closed-loop steps per episode (chosen)
    # steps of the demo push of `qgmg show-episode` and the planning tests (chosen; push.demo)
    demo_push_steps: int = num(40, 1, 10_000)


@dataclass(frozen=True)
class QueriesConfig:
    """Planning queries: random 80-step pushes cut at T_window in [24, 72] (paper)."""

    # training stream: labelled, trains both models (trajectories; paper) decisions.md#query-streams
    n_train_trajectories: int = num(990, 1, 10**7)
    # validation stream, for tuning; never stored (trajectories; chosen) decisions.md#query-streams
    n_val_trajectories: int = num(110, 1, 10**7)
    # test stream, read only by the evaluation (trajectories; paper) decisions.md#query-streams
    n_test_trajectories: int = num(110, 1, 10**7)
    queries_per_trajectory: int = num(5, 1, 100)  # distinct cut-offs per trajectory (paper)
    trajectory_steps: int = num(80, 2, 10_000)  # steps of a query trajectory (paper)
    t_window_min: int = num(24, 1, 10_000)  # earliest cut-off T_window (step; paper)
    t_window_max: int = num(72, 1, 10_000)  # latest cut-off T_window (step; paper)
    # The pushes the queries are cut from: push.queries.
    # query class: segments moving more than this * the largest segment's displacement (chosen)
    class_frac: float = num(0.5, 0.0, 1.0)


@dataclass(frozen=True)
class PushConfig:
    """One kind of random push (qgmg.sim.push.sample_push): a free target particle and a
    direction; the capsule starts a gap (m, surface to target) behind the target, clear of the
    tree and above the ground, approaches, then pushes on (turned by up to turn_deg) at a drawn
    pace, may back off, and every step may be jittered. A range with min = max draws nothing."""

    gap_min: float = num(0.01, 0.0, 1.0)  # smallest start gap, surface to target (m; chosen)
    gap_max: float = num(0.08, 0.0, 1.0)  # largest start gap (m; chosen)
    clearance: float = num(0.005, 0.0, 1.0)  # particles this far outside the capsule (m; chosen)
    max_tries: int = num(200, 1, 100_000)  # draws for a clear start (count; chosen)
    across_axis: bool = False  # push perpendicular to the capsule's axis (flag; chosen)
    end_above_ground: bool = False  # the path's end above the ground too (flag; chosen)
    # approach pace, 0 = none: the push closes the gap (fraction of sim.max_action; chosen)
    approach_speed: float = num(1.0, 0.0, 1.0)
    turn_deg: float = num(0.0, 0.0, 90.0)  # turn from the approach at most (deg; chosen)
    # the pace: "speed" draws speed_min..max, "depth" draws depth_min..max (choice; chosen)
    pace: str = choice("speed", "speed", "depth")
    speed_min: float = num(0.5, 0.0, 1.0)  # slowest pace (fraction of sim.max_action; chosen)
    speed_max: float = num(0.5, 0.0, 1.0)  # fastest pace (fraction of sim.max_action; chosen)
    depth_min: float = num(0.05, 0.0, 10.0)  # shallowest push past the target (m; chosen)
    depth_max: float = num(0.3, 0.0, 10.0)  # deepest push past the target (m; chosen)
    release_prob: float = num(0.0, 0.0, 1.0)  # chance of backing off (probability; chosen)
    release_after_min: float = num(0.4, 0.0, 1.0)  # earliest back-off (of the steps; chosen)
    noise: float = num(0.0, 0.0, 1.0)  # Gaussian jitter of every step (m per axis; chosen)


def _push(**values: Any) -> Any:
    return field(default_factory=lambda: PushConfig(**values))


@dataclass(frozen=True)
class PushesConfig:
    """The random pushes of the three samplers, one PushConfig each (push.queries.gap_min=...)."""

    # dynamics training data, qgmg.interactions (chosen) decisions.md#push-interactions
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
    # planning queries, qgmg.queries (paper's query generation) decisions.md#push-queries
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
    # the query of `qgmg show-episode` and the planning tests (chosen) decisions.md#push-demo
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

    popsize: int = num(20, 2, 10_000)  # CMA-ES lambda (count; paper)
    mean0: float = num(0.7, 0.0, 1.0)  # initial mean of every omega entry (paper)
    sigma0: float = num(0.3, 1e-6, 10.0)  # initial CMA-ES step size (chosen)
    w_dyn: float = num(0.005, 0.0, 100.0)  # weight of L1(omega) in the objective (paper)
    max_generations: int = num(30, 1, 100_000)  # CMA-ES generations at most (count; chosen)
    threshold: float = num(0.5, 0.0, 1.0)  # continuous omega >= this -> full resolution (chosen)
    # hold the contact segment at full resolution (flag; chosen) decisions.md#stage1-keep-contact
    keep_contact: bool = False
    # graphs per forward of the population rollout; 0 = one flat batch (count; chosen)
    batch_graphs: int = num(0, 0, 100_000)
    bf16: bool = False  # roll the population in bfloat16 (measured) decisions.md#stage1-bf16


@dataclass(frozen=True)
class Stage2Config:
    """Algorithm 1: closed-loop simplification (the paper gives no values for these)."""

    # I_grace, rejections in a row before stopping (count; chosen) decisions.md#stage2-i-grace
    i_grace: int = num(3, 1, 1000)
    # first K_max, segments removed at most (chosen) decisions.md#stage2-k-max
    k_max0: int = num(2, 1, 64)
    k_max_min: int = num(1, 1, 64)  # lower bound of K_max (count; chosen) decisions.md#stage2-k-max
    k_max_max: int = num(4, 1, 64)  # upper bound of K_max (count; chosen) decisions.md#stage2-k-max
    # accepted task cost above the best seen (m; paper's reported gap) decisions.md#stage2-eps-tol
    eps_tol: float = num(0.006, 0.0, 10.0)
    max_iterations: int = num(30, 1, 100_000)  # MPC episodes per query at most (count; chosen)
    # draws for a candidate not tried before; 0 = plain draw (chosen) decisions.md#stage2-redraws
    redraws: int = num(32, 0, 10_000)
    # R, episodes per candidate, same seeds for all (count; paper: 1) decisions.md#stage2-repeats
    repeats: int = num(1, 1, 64)
    # MPC at the prior must beat doing nothing (chosen) decisions.md#stage2-require-progress
    require_progress: bool = False
    # by how much it must beat doing nothing (m; chosen) decisions.md#stage2-require-progress
    progress_margin: float = num(0.002, 0.0, 10.0)
    # how a candidate is judged: "paper" (Algorithm 1: one mean of R episodes against the best
    # cost seen) or "evidence" (paired episodes against the prior) decisions.md#stage2-rule
    rule: str = choice("paper", "paper", "evidence")
    # evidence: episodes a candidate starts with, on seeds 0..r0-1 (count; chosen)
    r0: int = num(2, 2, 64)  # decisions.md#stage2-evidence
    r_max: int = num(8, 2, 64)  # evidence: episodes a candidate gets at most (count; chosen)
    r_step: int = num(2, 1, 64)  # evidence: episodes added while undecided (count; chosen)
    # evidence: one-sided confidence of the paired t bound (probability; chosen)
    confidence: float = num(0.9, 0.5, 0.9999)  # decisions.md#stage2-evidence
    # evidence: least spread the bound assumes (m; measured) decisions.md#stage2-evidence
    sd_floor: float = num(0.001, 0.0, 1.0)
    # evidence: episodes per query at most, reference included (count; chosen)
    max_episodes: int = num(64, 2, 100_000)  # decisions.md#stage2-evidence


@dataclass(frozen=True)
class GeneratorConfig:
    """Diffusion model generator (paper: DDPM, cosine schedule, T = 100, batches of 64)."""

    diffusion_steps: int = num(100, 1, 10_000)  # T, steps of the trained chain (count; paper)
    # reverse steps when sampling, respaced; 0 = all (count; paper) decisions.md#gen-sampling
    sample_steps: int = num(0, 0, 10_000)
    cosine_s: float = num(0.008, 0.0, 1.0)  # cosine schedule offset s (chosen: Nichol & Dhariwal)
    beta_max: float = num(0.999, 0.0, 1.0)  # clip of beta_t (chosen: Nichol & Dhariwal)
    batch: int = num(64, 1, 100_000)  # labels per minibatch (count; paper)
    val_frac: float = num(0.1, 0.0, 0.9)  # labels held out for validation (fraction; paper)
    latent: int = num(128, 4, 4096)  # width of the shared core (paper)
    mp_steps: int = num(10, 1, 64)  # message-passing steps (paper)
    mlp_layers: int = num(3, 1, 8)  # the shared core's MLP depth (paper: 3-layer MLPs)
    time_embed: int = num(32, 2, 1024)  # sinusoidal timestep embedding, even (width; chosen)
    # tree vertices joined to each effector vertex (count; chosen) decisions.md#gen-effector-k
    effector_k: int = num(8, 1, 4096)
    lr: float = num(1e-4, 1e-7, 1.0)  # Adam learning rate (chosen)
    grad_clip: float = num(1.0, 0.0, 1e6)  # global gradient-norm clip; 0 = off (chosen)
    # weight-average decay per step; 0 = last weights (paper) decisions.md#gen-ema
    ema_decay: float = num(0.0, 0.0, 0.9999)
    max_epochs: int = num(200, 1, 100_000)  # epochs at most (count; chosen)
    patience: int = num(10, 1, 1000)  # epochs without a new best val loss, then stop (chosen)
    val_repeats: int = num(4, 1, 1000)  # fixed (t, ε) draws per held-out query (count; chosen)
    plot_every: int = num(10, 1, 100_000)  # epochs between loss-curve redraws (count; chosen)
    # omega = per-segment majority of this many samples (count; paper: 1) decisions.md#gen-votes
    votes: int = num(1, 1, 1000)
    # a segment's output from its vertices': mean (paper), max or attention pooling (chosen)
    # decisions.md#gen-readout
    readout: str = choice("mean", "mean", "max", "attention")
    # what the network predicts: the noise ε (paper) or x_0 as a logit (chosen)
    # decisions.md#gen-target
    target: str = choice("eps", "eps", "x0")
    # each segment's nearness to the capsule, on its vertices and in its output (chosen; paper: no)
    # decisions.md#gen-target
    segment_token: bool = False
    # best weights and early stop by validation diffusion loss (paper) or by validation fit
    # (per-segment agreement of sampled ω with ω*; chosen) decisions.md#gen-select
    select: str = choice("loss", "loss", "fit")
    fit_steps: int = num(5, 1, 10_000)  # reverse steps of the per-epoch fit samples (count; chosen)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation on held-out queries (paper: 100)."""

    n_test: int = num(100, 1, 10**6)  # test queries evaluated (count; paper)
    # test queries planned alone, whose times count (count; chosen) decisions.md#eval-n-alone
    n_alone: int = num(100, 0, 10**6)
    bootstrap: int = num(2000, 10, 10**6)  # resamples of the 95% intervals (count; chosen)
    # resolution "matters" when minimal's cost >= this * full's (ratio; chosen: issue 9's bar)
    matters_ratio: float = num(1.5, 1.0, 100.0)
    # harder queries: do-nothing cost above this quantile of the test queries' (chosen)
    hard_quantile: float = num(0.5, 0.0, 0.99)
    class_samples: int = num(4, 1, 1000)  # generator samples per test query for Fig. 3 (chosen)
    class_queries: int = num(200, 1, 10**6)  # test queries for Fig. 3 at most (count; chosen)


@dataclass(frozen=True)
class RayConfig:
    """Orchestration: local mode by default, bounded in-flight fan-out."""

    num_cpus: int = num(2, 1, 100_000)  # CPUs of a local Ray (count; chosen)
    cpus_per_worker: int = num(1, 1, 256)  # CPUs a worker actor asks for (count; chosen)
    gpus_per_worker: float = num(0.0, 0.0, 8.0)  # GPUs a worker actor asks for (chosen)
    max_in_flight: int = num(4, 1, 100_000)  # tasks submitted at once at most (count; chosen)
    task_timeout_s: float = num(3600.0, 1.0, 10**6)  # a task's time limit (s; chosen)
    max_retries: int = num(3, 0, 100)  # retries of a failed task (count; chosen)
    object_store_gib: float = num(1.0, 0.1, 1024.0)  # a local Ray's object store (GiB; chosen)
    trajectories_per_task: int = num(4, 1, 4096)  # trajectories per world (count; chosen)
    interaction_batch: int = num(16, 1, 4096)  # envs collecting interactions (chosen)
    trainer_cpus: int = num(2, 1, 256)  # CPUs a trainer task asks for (count; chosen)
    trainer_gpus: float = num(0.0, 0.0, 8.0)  # GPUs a trainer asks for (chosen; cluster: 1)
    progress_every_s: float = num(5.0, 0.1, 3600.0)  # progress line period off a tty (s; chosen)
    # episodes a worker plans side by side, in lockstep (count; chosen) decisions.md#ray-lockstep
    lockstep_episodes: int = num(16, 1, 4096)
    # stage-2 queries per item, in lockstep batches (count; chosen) decisions.md#ray-stage2-item
    stage2_item_batches: int = num(4, 1, 1024)


@dataclass(frozen=True)
class StoreConfig:
    """Dataset store: Parquet and Zarr compression, Zarr chunking."""

    parquet_compression: str = choice("zstd", "zstd", "snappy", "gzip", "none")  # (chosen)
    parquet_level: int = num(3, 1, 22)  # zstd/gzip level; snappy and none ignore it (chosen)
    zarr_level: int = num(3, 1, 22)  # zstd level of every Zarr chunk (chosen)
    chunk_bytes: int = num(1 << 20, 1 << 12, 1 << 30)  # bytes per Zarr chunk (uncompressed; chosen)
    # an object-store lock's heartbeat period (s; chosen) decisions.md#store-lock
    lock_heartbeat_s: float = num(10.0, 0.1, 3600.0)
    # a lock is abandoned this long after its last beat (s; chosen) decisions.md#store-lock
    lock_stale_s: float = num(60.0, 1.0, 86400.0)


@dataclass(frozen=True)
class Config:
    """The whole configuration of a run."""

    # the preset the values start from; custom: the paper's (choice; qgmg.config.presets)
    preset: str = choice("paper", "paper", "local", "local-large", "tiny", "custom")
    seed: int = num(0, 0, 2**31 - 1)  # the run seed every random draw derives from (chosen)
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
