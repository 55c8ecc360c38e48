"""A run's trained models put to use outside the pipeline: load its dynamics model and
generator, sample ω for a planning query (s1, sG), and plan a closed-loop episode with them.

A thin face over what the evaluation already runs (``GNNDynamics``, ``ModelGenerator``,
``run_episode``); README.md's "Use the models" shows it whole::

    models = load_models("runs/demo")
    query = new_query(models, seed=1)
    omega = sample_omega(models, query.s1, query.sg)
    episode = plan(models, query.s1, query.sg)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from qgmg import config

if TYPE_CHECKING:
    from qgmg.models.generator import ModelGenerator
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.planning.episode import EpisodeResult
    from qgmg.queries import Query
    from qgmg.sim.state import State
    from qgmg.sim.tree import Tree
    from qgmg.sim.world import World


@dataclass
class Models:
    """A run's trained models, its tree and the world (batch 1) their plans execute in."""

    cfg: config.Config  # the run's config: the tree, the planner, the sampler's settings
    tree: Tree
    dynamics: GNNDynamics  # the learned dynamics behind the planner's interface
    generator: ModelGenerator  # M_θ(s1, sG): samples ω
    world: World  # the true physics, where a plan's actions are executed


def load_models(run_dir: str, *, device: str = "cpu", threads: int | None = None) -> Models:
    """The dynamics model and generator the run at ``run_dir`` (a folder or URI) trained, on
    ``device``; Taichi starts on ``threads`` CPU threads (default ``sim.threads``)."""
    from qgmg.graph import make_resolution
    from qgmg.models.checkpoint import DYNAMICS_CKPT, GENERATOR_CKPT
    from qgmg.models.dynamics import load_dynamics
    from qgmg.models.generator import ModelGenerator
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World
    from qgmg.store import Run

    run = Run.open(run_dir)
    cfg = config.from_dict(run.config, source=run.uri)
    for rel in (DYNAMICS_CKPT, GENERATOR_CKPT):
        if not run.exists(rel):
            raise FileNotFoundError(f"{run.uri}: {rel} is missing: train that model first")
    init_taichi(cfg.sim.arch, threads or cfg.sim.threads)
    tree = make_tree(cfg.tree)
    with run.local_file(DYNAMICS_CKPT) as path:  # the file itself, or a copy from S3
        model, _cfg, _meta = load_dynamics(path)
    with run.local_file(GENERATOR_CKPT) as path:
        generator = ModelGenerator.load(path, device=device)
    resolution = make_resolution(tree, cfg.graph)
    dynamics = GNNDynamics(model, resolution, cfg.sim, tree, device=device)
    return Models(cfg, tree, dynamics, generator, World(tree, cfg.sim, 1))


def new_query(models: Models, seed: int, *, tries: int = 20) -> Query:
    """A planning query cut from a random push of the run's tree, as the pipeline cuts its test
    queries, drawn from ``seed`` (a seed other than the run's gives queries it never saw): the
    first query of the first trajectory, of ``tries``, that yields one."""
    from qgmg.queries import sample_trajectory_queries

    for trajectory in range(tries):
        sample = sample_trajectory_queries(models.world, models.cfg, seed, trajectory, "test")
        if sample.queries:
            return sample.queries[0]
    raise ValueError(f"seed {seed}: none of {tries} random pushes gave a query; try another seed")


def sample_omega(
    models: Models, s1: State, sg: State, *, seed: int = 0, keep: Any = None
) -> np.ndarray:
    """ω (K,) int8 for planning from ``s1`` toward ``sg`` (B=1 States): the majority of
    ``generator.votes`` samples, as the evaluation's ``generator`` method draws it, with the
    segments set in ``keep`` (K,) at full resolution."""
    g = models.cfg.generator
    return models.generator.plan_omega(s1, sg, g.votes, keep, seed=seed, steps=g.sample_steps)


def plan(
    models: Models, s1: State, sg: State, omega: Any = None, *, seed: int = 0
) -> EpisodeResult:
    """A closed-loop MPC episode from ``s1`` toward ``sg``: MPPI (noise from ``seed``) over the
    learned dynamics at ``omega``, its actions executed in the true physics. Without ``omega``
    the generator chooses it (``sample_omega``), its sampling counted as planning time."""
    from qgmg.planning.episode import run_episode

    world, dyn, plan_cfg = models.world, models.dynamics, models.cfg.plan
    if omega is not None:
        omega = np.asarray(omega, np.int8)
        return run_episode(world, dyn, s1, sg, omega, plan_cfg, seed=seed)

    def choose(state: State, goal: State) -> np.ndarray:
        return sample_omega(models, state, goal, seed=seed)

    return run_episode(world, dyn, s1, sg, None, plan_cfg, seed=seed, generator=choose)
