"""The one dynamics interface the planner uses, and an oracle backed by the Taichi world.

A dynamics takes a true state, a resolution omega and S action sequences, builds its own graph
(that work is part of planning time) and returns the predicted positions of the graph's vertex
particles after every action. The GNN implements it in ``qgmg.models.dynamics``; the oracle here
steps S copies of the true physics, so MPPI and MPC can be tested apart from model quality.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

if TYPE_CHECKING:
    from qgmg.config import SimConfig
    from qgmg.graph import Resolution
    from qgmg.sim.state import State
    from qgmg.sim.tree import Tree


@dataclass
class Rollout:
    """Predicted vertex positions of S action sequences."""

    positions: torch.Tensor  # (S, H, V, 3) float32, after each of the H actions
    particles: np.ndarray  # (V,) int64 particle index of each vertex


class Dynamics(Protocol):
    """Anything MPPI can plan with: one batched rollout of S action sequences."""

    def rollout(self, state: State, omega: np.ndarray, actions: torch.Tensor) -> Rollout:
        """Roll (S, H, 3) displacement sequences from the B=1 ``state`` at resolution ``omega``."""
        ...


def check_actions(actions: torch.Tensor, samples: int | None = None) -> None:
    """Raise ValueError unless ``actions`` is a finite (S, H, 3) tensor (S = samples if given)."""
    if not isinstance(actions, torch.Tensor) or actions.ndim != 3 or actions.shape[2] != 3:
        shape = tuple(getattr(actions, "shape", ()))
        raise ValueError(f"actions: expected a (S, H, 3) tensor, got {shape}")
    if samples is not None and actions.shape[0] != samples:
        raise ValueError(f"actions: expected {samples} sequences, got {actions.shape[0]}")
    if not bool(torch.isfinite(actions).all()):
        raise ValueError("actions: contains NaN or inf")


class OracleDynamics:
    """The true physics as a Dynamics: a World of batch S, reset to the state for each rollout.

    Positions are those of the particles that ``resolution.vertices(omega)`` picks, i.e. the
    vertices of BuildGraph(state, omega); an env that goes unstable reports NaN positions from
    the step it did, so MPPI gives that sample zero weight.
    """

    def __init__(self, tree: Tree, sim_cfg: SimConfig, resolution: Resolution, samples: int):
        from qgmg.sim.world import World

        if samples < 1:
            raise ValueError(f"OracleDynamics: samples must be >= 1, got {samples}")
        self.tree = tree
        self.resolution = resolution
        self.samples = int(samples)
        self.world = World(tree, sim_cfg, batch=self.samples)

    def rollout(self, state: State, omega: np.ndarray, actions: torch.Tensor) -> Rollout:
        """Step the S sequences in the world from ``state``; true vertex positions (S, H, V, 3)."""
        from qgmg.graph import check_omega

        omega = check_omega(omega, self.tree.n_segments)
        check_actions(actions, self.samples)
        if len(state) != 1:
            raise ValueError(f"OracleDynamics.rollout: expected a B=1 state, got B={len(state)}")
        particles = np.asarray(self.resolution.vertices(omega), dtype=np.int64)
        acts = actions.detach().cpu().numpy().astype(np.float32)
        s, h = acts.shape[:2]
        out = np.empty((s, h, particles.size, 3), dtype=np.float32)
        self.world.set_state(state.repeat(self.samples))
        for t in range(h):
            unstable = self.world.step(np.ascontiguousarray(acts[:, t]))
            out[:, t] = self.world.get_state().pos[:, particles]
            out[unstable, t] = np.nan
        return Rollout(positions=torch.from_numpy(out), particles=particles)
