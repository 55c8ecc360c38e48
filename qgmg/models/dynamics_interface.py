"""The one dynamics interface: what the planner and stage 1 ask of any dynamics.

A dynamics takes a true state, a resolution omega and action sequences, builds its own graph
(that work is part of planning time) and returns the predicted positions of the graph's vertex
particles. Three calls cover every use: ``rollout`` (S action sequences at one omega: MPPI),
``rollouts`` (many such rollouts at once, of different states and omegas: lockstep episodes) and
``rollout_omegas`` (one action sequence at N omegas: a CMA-ES population in stage 1). The GNN
implements them batched (``qgmg.models.gnn_dynamics``); the oracle backed by the true physics
(``qgmg.planning.oracle``) implements them plainly, so MPPI, MPC and stage 1 can be tested
apart from model quality. This module sits low in ``models`` so that both can use it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from qgmg.graph import check_omega

if TYPE_CHECKING:
    from qgmg.graph import Resolution
    from qgmg.sim.state import State


@dataclass
class Rollout:
    """Predicted vertex positions of S action sequences."""

    positions: torch.Tensor  # (S, H, V, 3) float32, after each of the H actions
    particles: np.ndarray  # (V,) int64 particle index of each vertex


class Dynamics(Protocol):
    """Anything MPPI and stage 1 can plan with."""

    resolution: Resolution  # which particles are the vertices at each omega

    def rollout(self, state: State, omega: np.ndarray, actions: torch.Tensor) -> Rollout:
        """Roll (S, H, 3) displacement sequences from the B=1 ``state`` at resolution ``omega``."""
        ...

    def rollouts(
        self, states: list[State], omegas: list[np.ndarray], actions: list[torch.Tensor]
    ) -> list[Rollout]:
        """``rollout`` of many (B=1 state, omega, (S_e, H, 3) actions) at once (lockstep
        episodes); each result must not depend on the others in the call."""
        ...

    def rollout_omegas(
        self, state: State, omegas: np.ndarray, actions: torch.Tensor, batch_graphs: int = 0
    ) -> list[torch.Tensor]:
        """Final vertex positions (V_n, 3) after one (H, 3) sequence at each of N omegas (N, K).

        ``batch_graphs`` bounds how many graphs go through one batched call (0: all at once); a
        dynamics that does not batch over omegas may ignore it.
        """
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


def check_omega_rollout(
    state: State, omegas: np.ndarray, actions: torch.Tensor, k: int, batch_graphs: int, who: str
) -> np.ndarray:
    """Validate ``rollout_omegas`` arguments; returns the omegas as (N, K) int8.

    ``omegas`` must be N resolutions of K segments, ``actions`` a finite (H, 3) tensor, ``state``
    one env and ``batch_graphs`` >= 0; ``who`` names the caller in the error.
    """
    om = np.asarray(omegas)
    if om.ndim != 2 or not isinstance(actions, torch.Tensor) or actions.ndim != 2:
        shape = tuple(getattr(actions, "shape", ()))
        raise ValueError(
            f"{who}: expected omegas (N, K) and actions (H, 3), got {om.shape} and {shape}"
        )
    check_actions(actions.unsqueeze(0))
    if len(state) != 1:
        raise ValueError(f"{who}: expected a B=1 state, got B={len(state)}")
    if batch_graphs < 0:
        raise ValueError(f"{who}: batch_graphs must be >= 0, got {batch_graphs}")
    return np.stack([check_omega(o, k) for o in om]) if len(om) else om.astype(np.int8)
