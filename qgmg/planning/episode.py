"""The closed-loop MPC episode: plan with MPPI, execute T_replan actions in the world, repeat.

Planning time is measured as the paper does: all of MPPI (every batched rollout, including the
dynamics' graph encoding) plus model-generator sampling when a generator chooses omega.
Execution in the Taichi world and the do-nothing reference are not planning time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from qgmg.models.dynamics_interface import Dynamics
from qgmg.planning.cost import moved_mask, task_cost, trajectory_cost, vertex_goal_mask
from qgmg.planning.mppi import MPPI, MPPIOptions

if TYPE_CHECKING:
    from qgmg.config import PlanConfig
    from qgmg.sim.state import State
    from qgmg.sim.world import World

Generator = Callable[["State", "State"], np.ndarray]
"""A model generator: (current state s_t, goal s_G) -> omega (K,)."""


@dataclass
class EpisodeResult:
    """What one closed-loop episode did and what it cost."""

    final_cost: float  # eq. 2 on the true particles after the last executed action
    nothing_cost: float  # eq. 2 after the same number of steps without any action (reference)
    actions: np.ndarray  # (T, 3) executed end-effector displacements
    positions: np.ndarray  # (T+1, P, 3) true particle positions, s_1 first
    ee_path: np.ndarray  # (T+1, 3) capsule centre, s_1 first
    cost_per_step: np.ndarray  # (T+1,) eq. 2 of every true state, s_1 first
    omegas: np.ndarray  # (n_replans, K) the resolution each plan used
    planning_s: float  # all of MPPI incl. graph encoding and generator sampling
    generator_s: float  # the part of planning_s spent sampling omega
    n_replans: int
    mppi_iterations: int  # batched rollouts run in total
    wall_s: float  # the whole call, execution and the reference included
    unstable: bool  # the executing world went unstable (the episode stops there)

    @property
    def relative_cost(self) -> float:
        """final_cost / nothing_cost: below 1 the plan did better than standing still."""
        return self.final_cost / self.nothing_cost if self.nothing_cost > 0 else float("inf")


class _GoalPoints:
    """Goal vertices and masks per vertex set, cached: the same omega gives the same particles."""

    def __init__(self, goal_pos: np.ndarray, moved: np.ndarray):
        self._goal = goal_pos
        self._moved = moved
        self._cache: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}

    def __call__(self, particles: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        key = np.asarray(particles, dtype=np.int64).tobytes()
        if key not in self._cache:
            mask = torch.from_numpy(vertex_goal_mask(self._moved, particles))
            pos = torch.from_numpy(np.ascontiguousarray(self._goal[particles], dtype=np.float32))
            self._cache[key] = (pos, mask)
        return self._cache[key]


def _check_b1(name: str, state: State, n_particles: int) -> None:
    if len(state) != 1:
        raise ValueError(f"run_episode: {name} must be a B=1 state, got B={len(state)}")
    if state.pos.shape[1] != n_particles:
        raise ValueError(
            f"run_episode: {name} has {state.pos.shape[1]} particles, the world {n_particles}"
        )


def do_nothing_cost(
    world: World, s1: State, goal_pos: np.ndarray, mask: np.ndarray, steps: int
) -> float:
    """Eq. 2 after ``steps`` zero actions from ``s1`` (the tree settles or keeps swinging)."""
    world.set_state(s1)
    zero = np.zeros((1, 3), dtype=np.float32)
    for _ in range(steps):
        world.step(zero)
    return task_cost(world.get_state().pos[0], goal_pos, mask)


def run_episode(
    world: World,
    dynamics: Dynamics,
    s1: State,
    goal: State,
    omega: np.ndarray | None,
    plan_cfg: PlanConfig,
    *,
    seed: int,
    generator: Generator | None = None,
) -> EpisodeResult:
    """Closed-loop MPC from ``s1`` toward ``goal`` in the B=1 ``world`` with the given dynamics.

    ``omega`` is the resolution of every plan; or pass ``omega=None`` and a ``generator`` that
    samples it (once, or at every replan with ``plan_cfg.resample_omega``). The graph is rebuilt
    by the dynamics from the current true state at each replan.
    """
    from qgmg.graph import check_omega

    t_wall = time.perf_counter()
    if world.batch != 1:
        raise ValueError(f"run_episode: the executing world must have batch 1, got {world.batch}")
    k = world.tree.n_segments
    _check_b1("s1", s1, world.n_particles)
    _check_b1("goal", goal, world.n_particles)
    if (omega is None) == (generator is None):
        raise ValueError("run_episode: pass either omega or a generator that samples it, not both")
    if omega is not None:
        omega = check_omega(omega, k)

    goal_pos = goal.pos[0]
    moved = moved_mask(s1.pos[0], goal_pos, plan_cfg.delta)
    nothing = do_nothing_cost(world, s1, goal_pos, moved, plan_cfg.episode_steps)

    mppi = MPPI(MPPIOptions.from_config(plan_cfg, world.cfg.max_action), seed=seed)
    goal_points = _GoalPoints(goal_pos, moved)
    gamma = plan_cfg.gamma

    world.set_state(s1)
    state = world.get_state()
    positions, ee_path = [state.pos[0].copy()], [state.ee_pos[0].copy()]
    costs = [task_cost(state.pos[0], goal_pos, moved)]
    actions: list[np.ndarray] = []
    omegas: list[np.ndarray] = []
    planning_s = generator_s = 0.0
    unstable = False
    t = 0
    while t < plan_cfg.episode_steps and not unstable:
        t0 = time.perf_counter()
        if generator is not None and (not omegas or plan_cfg.resample_omega):
            omega = check_omega(generator(state, goal), k)
            generator_s += time.perf_counter() - t0
        current, w = state, omega

        def evaluate(acts: torch.Tensor, current=current, w=w) -> torch.Tensor:
            ro = dynamics.rollout(current, w, acts)
            gpos, gmask = goal_points(ro.particles)
            return trajectory_cost(ro.positions, gmask, gpos, gmask, gamma)

        plan = mppi.command(evaluate).numpy()
        planning_s += time.perf_counter() - t0
        omegas.append(np.asarray(omega).copy())

        n = min(plan_cfg.replan_every, plan_cfg.episode_steps - t)
        for a in plan[:n]:
            a = a[None].astype(np.float32)
            unstable = bool(world.step(a)[0])
            state = world.get_state()
            actions.append(a[0])
            positions.append(state.pos[0].copy())
            ee_path.append(state.ee_pos[0].copy())
            costs.append(task_cost(state.pos[0], goal_pos, moved))
            t += 1
            if unstable:
                break
        mppi.shift(n)

    return EpisodeResult(
        final_cost=float(costs[-1]),
        nothing_cost=float(nothing),
        actions=np.asarray(actions, dtype=np.float32).reshape(-1, 3),
        positions=np.stack(positions),
        ee_path=np.stack(ee_path),
        cost_per_step=np.asarray(costs, dtype=np.float64),
        omegas=np.stack(omegas),
        planning_s=planning_s,
        generator_s=generator_s,
        n_replans=len(omegas),
        mppi_iterations=mppi.iterations,
        wall_s=time.perf_counter() - t_wall,
        unstable=unstable,
    )
