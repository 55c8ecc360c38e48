"""The oracle dynamics: the true physics (a Taichi world) behind the one dynamics interface.

The interface (``Dynamics``, ``Rollout``) lives in ``qgmg.models.dynamics_interface``, below both
this oracle and the GNN; the oracle steps copies of the true physics, so MPPI, MPC and stage 1 can
be tested apart from model quality.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from qgmg.graph import check_omega
from qgmg.models.dynamics_interface import Rollout, check_actions, check_omega_rollout

if TYPE_CHECKING:
    from qgmg.config import SimConfig
    from qgmg.graph import Resolution
    from qgmg.sim.state import State
    from qgmg.sim.tree import Tree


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

    def rollouts(
        self, states: list[State], omegas: list[np.ndarray], actions: list[torch.Tensor]
    ) -> list[Rollout]:
        """``rollout`` for each (state, omega, actions) in turn (the world has one batch)."""
        return [self.rollout(s, o, a) for s, o, a in zip(states, omegas, actions, strict=True)]

    def rollout_omegas(
        self, state: State, omegas: np.ndarray, actions: torch.Tensor, batch_graphs: int = 0
    ) -> list[torch.Tensor]:
        """True final vertex positions after one (H, 3) sequence, picked for each omega (N, K).

        The physics does not depend on omega, so the sequence is stepped once (in every env of
        the world, which has ``samples`` of them) and each omega picks its vertices from the
        result; ``batch_graphs`` has nothing to bound here.
        """
        om = check_omega_rollout(
            state, omegas, actions, self.tree.n_segments, batch_graphs, "OracleDynamics"
        )
        acts = actions.detach().cpu().numpy().astype(np.float32)
        self.world.set_state(state.repeat(self.samples))
        unstable = np.zeros(self.samples, dtype=bool)
        for a in acts:
            unstable = self.world.step(np.ascontiguousarray(np.tile(a, (self.samples, 1))))
        final = self.world.get_state().pos[0].astype(np.float32)
        if unstable[0]:
            final = np.full_like(final, np.nan)
        return [torch.from_numpy(final[self.resolution.vertices(o)]) for o in om]
