"""Presets: their differences from the paper's defaults, as dotted overrides.

``paper`` is the defaults themselves; ``local`` scales the paper down so the whole pipeline
finishes on 2 CPU cores in minutes; ``local-large`` is ``local`` with more training labels;
``tiny`` is for tests. A line's comment says why it differs; the figures behind it are in
``docs/decisions.md`` under the anchor it names.
"""

from __future__ import annotations

from typing import Any

# 2 CPU cores, whole pipeline in minutes: a smaller tree and net, fewer and shorter episodes.
_LOCAL: dict[str, Any] = {
    "tree.n_particles": 600,
    # 20% of the particles, as the paper's 227 of 1317 (measured) decisions.md#local-graph
    "graph.n_full_vertices": 120,
    "model.latent": 48,
    "model.mp_steps": 3,
    # many short pushes; data and epochs are the demo's largest share (decisions.md#local-data)
    "interactions.n_interactions": 12_000,
    "interactions.steps_per_trajectory": 20,
    "interactions.shard_size": 1_000,
    # omega groups of 4, a faster rate over fewer epochs (measured) decisions.md#local-train
    "train.max_epochs": 12,
    "train.lr": 1.5e-3,
    "train.batch_graphs": 32,
    "train.omega_group": 4,
    "train.patience": 3,
    # planning dominates the demo's time: short horizon and episodes (decisions.md#local-plan)
    "plan.horizon": 8,
    "plan.episode_steps": 20,
    # the iCEM-style sampler, 112 rollouts an episode (measured) decisions.md#plan-samples
    "plan.samples": 16,
    "plan.iters_first": 3,
    "plan.iters_after": 1,
    "plan.noise_beta": 2.0,
    "plan.elites": 2,
    "plan.noise_decay": 0.8,
    "plan.demo_push_steps": 16,
    # ~198 training queries and 100 test and 100 validation queries (decisions.md#local-queries)
    "queries.n_train_trajectories": 99,
    "queries.n_val_trajectories": 50,
    "queries.n_test_trajectories": 50,
    "queries.queries_per_trajectory": 2,
    "queries.trajectory_steps": 24,
    "queries.t_window_min": 10,
    "queries.t_window_max": 20,
    # starts within MPPI's reach in an 8-step horizon (decisions.md#local-query-pushes)
    "push.queries.gap_min": 0.005,
    "push.queries.gap_max": 0.03,
    "push.queries.clearance": 0.0025,  # half the smallest gap, as in the paper preset
    "push.queries.depth_max": 0.2,  # goals 20 steps can reach decisions.md#local-query-pushes
    "stage1.max_generations": 6,
    # every label's prior holds the contact segment (measured) decisions.md#stage1-keep-contact
    "stage1.keep_contact": True,
    "stage2.max_iterations": 4,
    "stage2.i_grace": 2,
    "stage2.eps_tol": 0.003,  # the paper's 0.006 is too loose here decisions.md#stage2-eps-tol
    # no label where MPC at the prior cannot beat doing nothing decisions.md#stage2-require-progress
    "stage2.require_progress": True,
    # paired episodes against the prior, an ordered search (measured) decisions.md#stage2-rule
    "stage2.rule": "evidence",
    # at most 4 paired episodes, at 80 %: ~3.8x the paper rule's episodes a label, not ~7x
    "stage2.r_max": 4,  # (measured) decisions.md#stage2-evidence
    "stage2.confidence": 0.8,
    "stage2.max_episodes": 32,
    "generator.latent": 48,
    "generator.mp_steps": 3,
    "generator.lr": 1e-3,
    "generator.max_epochs": 150,  # room to stop early (measured) decisions.md#local-generator
    "generator.batch": 16,  # ~125 training labels: 8 steps an epoch decisions.md#local-generator
    "generator.patience": 20,
    "generator.ema_decay": 0.99,  # sample the weights' moving average (decisions.md#gen-ema)
    "generator.diffusion_steps": 50,  # sampling time is planning time decisions.md#gen-sampling
    "generator.sample_steps": 10,
    # pool a segment's vertices by attention, not the mean (chosen) decisions.md#gen-readout
    "generator.readout": "attention",
    # predict x_0 as logits, with each segment's capsule distance as a token (measured)
    "generator.target": "x0",  # decisions.md#gen-target
    "generator.segment_token": True,
    # omega = majority of 5 samples, not 1 (measured) decisions.md#gen-votes
    "generator.votes": 5,
    "eval.n_test": 100,
    "eval.n_alone": 30,  # 30 planned alone for their times (chosen) decisions.md#eval-n-alone
    "eval.bootstrap": 1000,
}

_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "paper": {},
    "local": _LOCAL,
    # local with about three times the training labels (measured) decisions.md#local-large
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
        "stage2.rule": "evidence",
        "stage2.r_max": 4,
        "stage2.max_episodes": 16,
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
DEFAULT_PRESET = "local"  # what a command runs without --preset: 2 CPU cores, minutes


def preset_overrides(name: str) -> dict[str, Any]:
    """The dotted overrides of preset ``name`` over the paper's defaults (a copy)."""
    return dict(_PRESET_OVERRIDES[name])
