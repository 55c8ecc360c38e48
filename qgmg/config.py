"""Every number of qgmg in one typed, frozen config tree.

The defaults are the paper's numbers (preset ``paper``). ``local`` scales the paper down so the whole
pipeline finishes on 2 CPU cores in minutes; ``tiny`` is for tests. Same code, all three.

A field's allowed range lives in its metadata (``num(default, lo, hi)``); ``validate`` checks every
field, and ``override`` parses ``section.key=value`` strings against the field's declared type.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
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
    taper: float = num(0.6, 0.1, 1.0)  # child radius / parent radius at the fork


@dataclass(frozen=True)
class SimConfig:
    """Taichi tree physics and the capsule end-effector."""

    dt: float = num(0.05, 1e-4, 1.0)  # seconds per control step
    substeps: int = num(25, 1, 1000)
    solver_iterations: int = num(4, 1, 200)  # constraint iterations per substep
    gravity: float = num(-9.81, -50.0, 0.0)  # m/s^2 along z
    damping: float = num(2.0, 0.0, 1000.0)  # 1/s, velocity damping toward rest
    stiffness: float = num(1.0, 0.0, 1.0)  # shape-matching stiffness at the tips (0..1)
    stiffness_base: float = num(1.0, 0.0, 1.0)  # ... at the trunk (stiffer toward the base)
    capsule_radius: float = num(0.05, 0.005, 1.0)  # metres (paper: a large cylindrical effector)
    capsule_half_length: float = num(0.15, 0.0, 2.0)  # metres, half the axis segment
    max_action: float = num(0.02, 1e-4, 1.0)  # metres per control step, per axis clip
    velocity_history: int = num(5, 1, 32)  # last N end-effector velocity commands (paper: 5)
    unstable_speed: float = num(20.0, 0.1, 1e4)  # m/s: any particle faster -> env unstable
    unstable_strain: float = num(0.5, 0.01, 10.0)  # relative edge stretch past which -> unstable
    pin_height: float = num(0.05, 0.0, 1.0)  # metres: particles below are pinned to the base
    arch: str = choice("cpu", "cpu", "cuda", "gpu")
    threads: int = num(2, 1, 256)


@dataclass(frozen=True)
class GraphConfig:
    """BuildGraph(s, omega): vertices, k-NN edges, end-effector contact edges."""

    n_full_vertices: int = num(227, 8, 100_000)  # vertices at omega = 1^K (paper: 1317 -> 227)
    knn_k: int = num(4, 1, 64)  # first k of the k-NN grown until connected
    contact_radius: float = num(0.12, 0.0, 5.0)  # metres: effector-to-vertex edges within this
    velocity_history: int = num(5, 1, 32)  # velocity frames per vertex feature


@dataclass(frozen=True)
class ModelConfig:
    """Encode-Process-Decode GNN core (paper: 3-layer MLPs of 128, 10 message-passing steps)."""

    latent: int = num(128, 4, 4096)
    mp_steps: int = num(10, 1, 64)
    mlp_layers: int = num(3, 1, 8)
    noise_std: float = num(3e-4, 0.0, 1.0)  # random-walk input noise in training (metres)
    bf16: bool = True  # bfloat16 autocast at inference where accuracy holds
    chunk_graphs: int = num(8, 1, 4096)  # inference chunk: smaller tensors stay in cache


@dataclass(frozen=True)
class InteractionsConfig:
    """Random interaction data (s_t, a_t, s_t+1, omega) for dynamics training."""

    n_interactions: int = num(600_000, 1, 10**9)  # paper: 600K
    steps_per_trajectory: int = num(40, 1, 10_000)
    shard_size: int = num(2_000, 1, 10**7)  # interactions per Zarr shard


@dataclass(frozen=True)
class TrainConfig:
    """Dynamics-model trainer."""

    lr: float = num(1e-4, 1e-7, 1.0)
    batch_graphs: int = num(16, 1, 4096)
    max_epochs: int = num(100, 1, 100_000)
    patience: int = num(5, 1, 1000)  # epochs without validation improvement before stopping
    val_frac: float = num(0.1, 0.0, 0.9)
    rollout_steps: int = num(10, 1, 1000)  # steps in the held-out rollout figure and metric


@dataclass(frozen=True)
class PlanConfig:
    """Task cost, planning cost and MPPI (paper's MPPI table)."""

    delta: float = num(0.01, 0.0, 1.0)  # metres: a particle 'moves' past this (eq. 1)
    horizon: int = num(32, 1, 1000)
    samples: int = num(64, 1, 100_000)
    replan_every: int = num(4, 1, 1000)  # T_replan
    gamma: float = num(0.95, 0.0, 1.0)
    iters_first: int = num(5, 1, 100)
    iters_after: int = num(3, 1, 100)
    noise_var: float = num(3.6e-5, 0.0, 1.0)  # variance of the displacement noise (m^2)
    temperature: float = num(1e-3, 1e-12, 1e6)  # MPPI lambda
    episode_steps: int = num(80, 1, 10_000)  # closed-loop steps per episode


@dataclass(frozen=True)
class QueriesConfig:
    """Planning queries: random 80-step pushes cut at T_window in [24, 72] (paper)."""

    n_trajectories: int = num(1_100, 1, 10**7)
    queries_per_trajectory: int = num(5, 1, 100)  # paper: 5500 queries
    trajectory_steps: int = num(80, 2, 10_000)
    t_window_min: int = num(24, 1, 10_000)
    t_window_max: int = num(72, 1, 10_000)
    test_frac: float = num(0.1, 0.0, 0.9)  # held out from both trainers for evaluation


@dataclass(frozen=True)
class Stage1Config:
    """CMA-ES on dynamics accuracy (paper: lambda = 20, mean 0.7, w_dyn = 0.005)."""

    popsize: int = num(20, 2, 10_000)
    mean0: float = num(0.7, 0.0, 1.0)
    sigma0: float = num(0.3, 1e-6, 10.0)
    w_dyn: float = num(0.005, 0.0, 100.0)
    max_generations: int = num(30, 1, 100_000)
    threshold: float = num(0.5, 0.0, 1.0)  # continuous omega >= threshold -> full resolution


@dataclass(frozen=True)
class Stage2Config:
    """Algorithm 1: closed-loop simplification."""

    i_grace: int = num(3, 1, 1000)
    k_max0: int = num(2, 1, 64)
    k_max_min: int = num(1, 1, 64)
    k_max_max: int = num(4, 1, 64)
    eps_tol: float = num(0.006, 0.0, 10.0)  # metres of task cost above the best seen
    max_iterations: int = num(30, 1, 100_000)


@dataclass(frozen=True)
class GeneratorConfig:
    """Diffusion model generator (paper: DDPM, cosine schedule, T = 100, batches of 64)."""

    diffusion_steps: int = num(100, 1, 10_000)
    cosine_s: float = num(0.008, 0.0, 1.0)
    beta_max: float = num(0.999, 0.0, 1.0)
    batch: int = num(64, 1, 100_000)
    val_frac: float = num(0.1, 0.0, 0.9)
    latent: int = num(128, 4, 4096)
    mp_steps: int = num(10, 1, 64)
    lr: float = num(1e-4, 1e-7, 1.0)
    max_epochs: int = num(200, 1, 100_000)
    patience: int = num(10, 1, 1000)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation on held-out queries (paper: 100)."""

    n_test: int = num(100, 1, 10**6)
    bootstrap: int = num(2000, 10, 10**6)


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


@dataclass(frozen=True)
class Config:
    """The whole configuration of a run."""

    preset: str = choice("paper", "paper", "local", "tiny", "custom")
    seed: int = num(0, 0, 2**31 - 1)
    tree: TreeConfig = field(default_factory=TreeConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    interactions: InteractionsConfig = field(default_factory=InteractionsConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    queries: QueriesConfig = field(default_factory=QueriesConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    ray: RayConfig = field(default_factory=RayConfig)


# --------------------------------------------------------------------------------------------
# Presets: differences from the paper, as dotted overrides (so a reader sees what was scaled).
# --------------------------------------------------------------------------------------------

_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "paper": {},
    # 2 CPU cores, whole pipeline in minutes: a smaller tree and net, fewer and shorter episodes.
    "local": {
        "tree.n_particles": 600,
        "graph.n_full_vertices": 120,
        "model.latent": 48,
        "model.mp_steps": 3,
        "interactions.n_interactions": 6_000,
        "interactions.shard_size": 1_000,
        "train.max_epochs": 30,
        "train.lr": 1e-3,
        "plan.horizon": 12,
        "plan.samples": 32,
        "plan.episode_steps": 24,
        "queries.n_trajectories": 40,
        "queries.queries_per_trajectory": 3,
        "stage1.max_generations": 10,
        "stage2.max_iterations": 8,
        "generator.latent": 48,
        "generator.mp_steps": 3,
        "generator.lr": 1e-3,
        "generator.max_epochs": 150,
        "eval.n_test": 12,
        "eval.bootstrap": 1000,
    },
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
        "queries.n_trajectories": 2,
        "queries.queries_per_trajectory": 2,
        "queries.trajectory_steps": 12,
        "queries.t_window_min": 4,
        "queries.t_window_max": 10,
        "queries.test_frac": 0.25,
        "stage1.popsize": 6,
        "stage1.max_generations": 3,
        "stage2.max_iterations": 3,
        "stage2.i_grace": 1,
        "generator.diffusion_steps": 20,
        "generator.latent": 16,
        "generator.mp_steps": 2,
        "generator.max_epochs": 3,
        "generator.batch": 8,
        "eval.n_test": 2,
        "eval.bootstrap": 100,
    },
}

PRESETS: tuple[str, ...] = tuple(_PRESET_OVERRIDES)


def preset(name: str, overrides: list[str] | dict[str, Any] | None = None) -> Config:
    """The named preset (``paper`` | ``local`` | ``tiny``), with optional dotted overrides."""
    if name not in _PRESET_OVERRIDES:
        raise ConfigError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    cfg = _apply(Config(preset=name), _PRESET_OVERRIDES[name])
    if overrides:
        cfg = override(cfg, overrides)
    return cfg


def override(cfg: Config, overrides: list[str] | dict[str, Any]) -> Config:
    """Apply ``["sim.substeps=30", ...]`` (strings parsed by field type) or a {dotted: value} dict."""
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


def from_dict(data: dict[str, Any]) -> Config:
    """Rebuild and validate a config from ``to_dict`` output; unknown keys are errors."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                flat[f"{key}.{sub}"] = v
        else:
            flat[key] = value
    return _apply(Config(), flat)


def load(path: str | Path) -> Config:
    """Load a config JSON file written by ``save`` (or by hand)."""
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object of config sections")
    return from_dict(data)


def save(cfg: Config, path: str | Path) -> None:
    """Write the config as JSON."""
    Path(path).write_text(dumps(cfg) + "\n")


def validate(cfg: Config) -> Config:
    """Check every field's type and range; raise ConfigError naming the key, else return cfg."""
    for sec_name, sec, f in _fields(cfg):
        key = f"{sec_name}.{f.name}" if sec_name else f.name
        _check(key, f, getattr(sec, f.name))
    if cfg.queries.t_window_min > cfg.queries.t_window_max:
        raise ConfigError("queries.t_window_min must be <= queries.t_window_max")
    if cfg.queries.t_window_max > cfg.queries.trajectory_steps:
        raise ConfigError("queries.t_window_max must be <= queries.trajectory_steps")
    if not cfg.stage2.k_max_min <= cfg.stage2.k_max0 <= cfg.stage2.k_max_max:
        raise ConfigError("stage2 needs k_max_min <= k_max0 <= k_max_max")
    if cfg.graph.n_full_vertices > cfg.tree.n_particles:
        raise ConfigError("graph.n_full_vertices must be <= tree.n_particles")
    return cfg


# --------------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------------


def _fields(cfg: Config):
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            for sf in dataclasses.fields(value):
                yield f.name, value, sf
        else:
            yield "", cfg, f


def _field_type(owner: Any, f: dataclasses.Field) -> type:
    hints = typing.get_type_hints(type(owner))
    return hints[f.name]


def _lookup(cfg: Config, key: str) -> tuple[Any, dataclasses.Field]:
    parts = key.split(".")
    sections = {f.name: f for f in dataclasses.fields(cfg)}
    if len(parts) == 1 and parts[0] in sections and not dataclasses.is_dataclass(
        getattr(cfg, parts[0])
    ):
        return cfg, sections[parts[0]]
    if len(parts) != 2 or parts[0] not in sections:
        known = ", ".join(sorted(sections))
        raise ConfigError(f"unknown config key {key!r}; sections are: {known}")
    sec = getattr(cfg, parts[0])
    names = {f.name: f for f in dataclasses.fields(sec)}
    if parts[1] not in names:
        raise ConfigError(
            f"unknown config key {key!r}; {parts[0]} has: {', '.join(sorted(names))}"
        )
    return sec, names[parts[1]]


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
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{key}={value!r} is out of range: allowed [{lo}, {hi}]")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}={value!r}: expected one of {', '.join(choices)}")
    del typ


def _apply(cfg: Config, pairs: dict[str, Any]) -> Config:
    by_section: dict[str, dict[str, Any]] = {}
    top: dict[str, Any] = {}
    for key, value in pairs.items():
        owner, f = _lookup(cfg, key)
        if isinstance(f.default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if owner is cfg:
            top[f.name] = value
        else:
            by_section.setdefault(key.split(".")[0], {})[f.name] = value
    changes = dict(top)
    for sec_name, vals in by_section.items():
        changes[sec_name] = dataclasses.replace(getattr(cfg, sec_name), **vals)
    return validate(dataclasses.replace(cfg, **changes))


def add_arguments(parser: Any) -> None:
    """Add ``--preset``, ``--config`` and repeatable ``--set section.key=value`` to an argparse parser."""
    parser.add_argument("--preset", default="local", choices=PRESETS, help="config preset")
    parser.add_argument("--config", default=None, help="a config JSON file (overrides --preset)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config value, e.g. --set sim.substeps=30 (repeatable)",
    )


def from_arguments(args: Any) -> Config:
    """The config named by parsed ``add_arguments`` options."""
    cfg = load(args.config) if args.config else preset(args.preset)
    return override(cfg, args.overrides) if args.overrides else cfg
