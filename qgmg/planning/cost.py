"""Task cost (paper eq. 1-2) on true particles and the planning cost c_plan on graph vertices.

The task cost is what an episode is judged by: the mean distance to the goal of the particles that
the query moves. The planning cost is what MPPI minimises: a masked chamfer distance between the
(possibly simplified) graph's vertices and the goal graph's vertices, so graphs of any resolution
can be scored against the same goal.
"""

from __future__ import annotations

import numpy as np
import torch


def _check_points(name: str, arr: np.ndarray | torch.Tensor, n: int | None = None) -> None:
    if arr.ndim < 2 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., N, 3), got {tuple(arr.shape)}")
    if n is not None and arr.shape[-2] != n:
        raise ValueError(f"{name}: expected {n} points, got {arr.shape[-2]}")


def moved_mask(s1_pos: np.ndarray, sg_pos: np.ndarray, delta: float) -> np.ndarray:
    """Eq. 1: a (P,) bool mask of the particles with ||s1 - sG|| > delta.

    Raises ValueError when no particle moved: eq. 2 is then undefined (0/0) and the query is empty.
    """
    s1 = np.asarray(s1_pos, dtype=np.float64)
    sg = np.asarray(sg_pos, dtype=np.float64)
    if s1.ndim != 2 or s1.shape[1] != 3 or s1.shape != sg.shape:
        raise ValueError(
            f"moved_mask: expected s1_pos and sG_pos of the same shape (P, 3), "
            f"got {s1.shape} and {sg.shape}"
        )
    if not delta >= 0:
        raise ValueError(f"moved_mask: delta must be >= 0, got {delta}")
    mask = np.linalg.norm(s1 - sg, axis=1) > delta
    if not mask.any():
        raise ValueError(
            f"moved_mask: no particle moved more than delta={delta} m between s1 and sG; "
            "the task cost (eq. 2) is undefined for such a query"
        )
    return mask


def task_cost(pos: np.ndarray, goal: np.ndarray, mask: np.ndarray) -> float | np.ndarray:
    """Eq. 2: mean Euclidean distance to the goal over the masked (moved) particles.

    ``pos`` is (..., P, 3); returns a float for (P, 3) input, else an array of the leading shape.
    """
    pos = np.asarray(pos, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    mask = np.asarray(mask)
    _check_points("task_cost pos", pos)
    if goal.shape != pos.shape[-2:]:
        raise ValueError(f"task_cost: goal must be {pos.shape[-2:]}, got {goal.shape}")
    if mask.shape != (pos.shape[-2],) or mask.dtype != bool:
        raise ValueError(f"task_cost: mask must be a ({pos.shape[-2]},) bool array")
    if not mask.any():
        raise ValueError("task_cost: mask selects no particle (eq. 2 divides by sum(m))")
    dist = np.linalg.norm(pos[..., mask, :] - goal[mask], axis=-1)
    out = dist.mean(axis=-1)
    return float(out) if out.ndim == 0 else out


def vertex_goal_mask(moved: np.ndarray, particles: np.ndarray) -> np.ndarray:
    """The eq. 1 mask restricted to a graph's vertex particles, (V,) bool.

    Fallback (documented): when none of the vertex particles moved more than delta -- a coarse
    graph whose representatives all sit in still parts of their segments -- every vertex is
    used, so c_plan still pulls the graph toward the goal instead of being identically zero.
    """
    moved = np.asarray(moved, dtype=bool)
    particles = np.asarray(particles, dtype=np.int64)
    if particles.ndim != 1 or particles.size == 0:
        raise ValueError(
            f"vertex_goal_mask: particles must be a non-empty (V,) array, got {particles.shape}"
        )
    if particles.min() < 0 or particles.max() >= moved.shape[0]:
        raise ValueError(f"vertex_goal_mask: particle indices must lie in [0, {moved.shape[0]})")
    sub = moved[particles]
    return sub if sub.any() else np.ones_like(sub)


def c_plan(
    vertex_pos: torch.Tensor,
    vertex_mask: torch.Tensor,
    goal_pos: torch.Tensor,
    goal_mask: torch.Tensor,
) -> torch.Tensor:
    """The paper's planning cost: masked chamfer distance with squared distances, both directions.

    ``vertex_pos`` (..., V, 3) is batched over any leading dims (samples, horizon); ``goal_pos``
    (G, 3). Sums (not means) over masked points, as in the paper's formula; returns (...).
    """
    _check_points("c_plan vertex_pos", vertex_pos)
    _check_points("c_plan goal_pos", goal_pos)
    if goal_pos.ndim != 2:
        raise ValueError(f"c_plan: goal_pos must be (G, 3), got {tuple(goal_pos.shape)}")
    v, g = vertex_pos.shape[-2], goal_pos.shape[0]
    if vertex_mask.shape != (v,) or vertex_mask.dtype != torch.bool:
        raise ValueError(f"c_plan: vertex_mask must be a ({v},) bool tensor")
    if goal_mask.shape != (g,) or goal_mask.dtype != torch.bool:
        raise ValueError(f"c_plan: goal_mask must be a ({g},) bool tensor")
    n_v, n_g = int(vertex_mask.sum()), int(goal_mask.sum())
    if n_v == 0 and n_g == 0:
        return vertex_pos.new_zeros(vertex_pos.shape[:-2])
    if n_v == 0 or n_g == 0:
        # min over an empty set is undefined: one side has points to match and the other none.
        raise ValueError(
            f"c_plan: {n_v} masked vertices against {n_g} masked goal points; "
            "both masks must be empty or both non-empty"
        )
    return _chamfer(vertex_pos[..., vertex_mask, :], goal_pos[goal_mask])


def _chamfer(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Unmasked two-way chamfer with squared distances: x (..., V, 3) against y (G, 3)."""
    # Direct differences rather than |x|^2 + |y|^2 - 2xy: exact (no cancellation), small sizes.
    d2 = (x.unsqueeze(-2) - y.to(x.dtype)).square().sum(-1)  # (..., V, G)
    return d2.amin(dim=-1).sum(-1) + d2.amin(dim=-2).sum(-1)


def discount_weights(horizon: int, gamma: float) -> torch.Tensor:
    """Weights gamma^(t - H) for t = 1..H (the paper's trajectory-cost formula), (H,) float32.

    gamma^(t-H) = gamma^t / gamma^H: the ordinary discount gamma^t rescaled so that the last step
    weighs 1. With gamma < 1 the exponent t - H <= 0, so *earlier* steps weigh more (t = 1 weighs
    gamma^(1-H), about 4.9 at H = 32, gamma = 0.95); this is the paper's formula, kept as written.
    """
    if horizon < 1:
        raise ValueError(f"discount_weights: horizon must be >= 1, got {horizon}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"discount_weights: gamma must be in (0, 1], got {gamma}")
    t = torch.arange(1, horizon + 1, dtype=torch.float64)
    return (gamma ** (t - horizon)).to(torch.float32)


def trajectory_cost(
    positions: torch.Tensor,
    vertex_mask: torch.Tensor,
    goal_pos: torch.Tensor,
    goal_mask: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """Sum over t of gamma^(t-H) c_plan(z_t, z_G) for rollouts ``positions`` (S, H, V, 3) -> (S,).

    The masks are applied once for all steps; distances go one horizon step at a time, so
    memory stays S*V'*G' rather than S*H*V'*G'.
    """
    if positions.ndim != 4:
        raise ValueError(
            f"trajectory_cost: positions must be (S, H, V, 3), got {tuple(positions.shape)}"
        )
    s, h = positions.shape[:2]
    # c_plan on the first step validates shapes and masks (and the empty-mask cases) for all.
    first = c_plan(positions[:, 0], vertex_mask, goal_pos, goal_mask)
    if not bool(vertex_mask.any()):
        return first
    w = discount_weights(h, gamma).to(positions.dtype)
    x = positions[:, :, vertex_mask]
    y = goal_pos[goal_mask]
    total = w[0] * first
    for t in range(1, h):
        total = total + w[t] * _chamfer(x[:, t], y)
    return total
