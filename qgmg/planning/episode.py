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
    wall_s: float  # the whole call, execution and the reference included (shared: / batch)
    unstable: bool  # the executing world went unstable (the episode stops there)
    batch: int = 1  # episodes run together in lockstep (planning_s is measured alone at 1)
    # The MPPI plan made at each replan, (n_replans, horizon, 3) end-effector displacements, and
    # the executed step each was made at (n_replans,): what a viewer draws as the planned path.
    plans: np.ndarray | None = None
    plan_steps: np.ndarray | None = None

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


def do_nothing_costs(
    world: World, starts: State, goals: list[np.ndarray], masks: list[np.ndarray], steps: int
) -> np.ndarray:
    """Eq. 2 after ``steps`` zero actions from ``starts`` (B = the world's batch) for the first
    len(goals) envs: the reference of standing still (the tree settles or keeps swinging)."""
    world.set_state(starts)
    zero = np.zeros((world.batch, 3), dtype=np.float32)
    for _ in range(steps):
        world.step(zero)
    final = world.get_state().pos
    return np.array(
        [task_cost(final[e], g, m) for e, (g, m) in enumerate(zip(goals, masks, strict=True))]
    )


@dataclass(frozen=True)
class EpisodeSpec:
    """One closed-loop episode to run: its query, its resolution (or a generator), its noise."""

    s1: State  # B=1 start
    goal: State  # B=1 goal
    omega: np.ndarray | None  # the resolution of every plan, or None with a generator
    seed: int  # MPPI noise
    generator: Generator | None = None  # samples omega (once, or at every replan)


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
    """Closed-loop MPC from ``s1`` toward ``goal`` in the B=1 ``world`` with the given dynamics,
    planned alone: its ``planning_s`` is the paper's planning time.

    ``omega`` is the resolution of every plan; or pass ``omega=None`` and a ``generator`` that
    samples it (once, or at every replan with ``plan_cfg.resample_omega``). The graph is rebuilt
    by the dynamics from the current true state at each replan.
    """
    if world.batch != 1:
        raise ValueError(f"run_episode: the executing world must have batch 1, got {world.batch}")
    spec = EpisodeSpec(s1, goal, omega, seed, generator)
    return run_episodes(world, dynamics, [spec], plan_cfg)[0]


def run_episodes(
    world: World, dynamics: Dynamics, specs: list[EpisodeSpec], plan_cfg: PlanConfig
) -> list[EpisodeResult]:
    """E closed-loop episodes in lockstep: env e of the world (batch E) executes episode e, each
    episode has its own MPPI and noise, and every MPPI iteration of all of them is one call to
    ``dynamics.rollouts`` (graphs of mixed resolutions in shared forwards).

    An episode's result does not depend on what it runs beside: the world steps its envs
    independently, each planner draws from its own generator, and the dynamics keep every graph
    apart. Planning time is shared, though: with E > 1 each episode is given the batch's planning
    time divided among the episodes still planning (``batch`` says how many ran together), so the
    paper's planning time comes from episodes run alone (E = 1).
    """
    from qgmg.graph import check_omega
    from qgmg.sim.state import State

    t_wall = time.perf_counter()
    e_all = len(specs)
    if e_all < 1 or world.batch < e_all:
        raise ValueError(
            f"run_episodes: the world's batch ({world.batch}) must hold the episodes ({e_all}, "
            "at least 1)"
        )
    k = world.tree.n_segments
    omegas: list[np.ndarray | None] = []
    for i, sp in enumerate(specs):
        name = "" if e_all == 1 else f" of episode {i}"
        _check_b1("s1" + name, sp.s1, world.n_particles)
        _check_b1("goal" + name, sp.goal, world.n_particles)
        if (sp.omega is None) == (sp.generator is None):
            raise ValueError(
                "run_episode: pass either omega or a generator that samples it, not both"
            )
        omegas.append(None if sp.omega is None else check_omega(sp.omega, k))

    goals = [sp.goal.pos[0] for sp in specs]
    moved = [
        moved_mask(sp.s1.pos[0], g, plan_cfg.delta) for sp, g in zip(specs, goals, strict=True)
    ]
    # Envs beyond the episodes idle at the first start (a world is compiled per batch size, so
    # callers keep a few sizes and fill them).
    starts = State.concat([sp.s1 for sp in specs] + [specs[0].s1] * (world.batch - e_all))
    nothing = do_nothing_costs(world, starts, goals, moved, plan_cfg.episode_steps)

    options = MPPIOptions.from_config(plan_cfg, world.cfg.max_action)
    mppis = [MPPI(options, seed=sp.seed) for sp in specs]
    goal_points = [_GoalPoints(g, m) for g, m in zip(goals, moved, strict=True)]
    gamma = plan_cfg.gamma

    world.set_state(starts)
    state = world.get_state()
    positions = [[state.pos[e].copy()] for e in range(e_all)]
    ee_path = [[state.ee_pos[e].copy()] for e in range(e_all)]
    costs = [[task_cost(state.pos[e], goals[e], moved[e])] for e in range(e_all)]
    actions: list[list[np.ndarray]] = [[] for _ in range(e_all)]
    used: list[list[np.ndarray]] = [[] for _ in range(e_all)]
    planned: list[list[np.ndarray]] = [[] for _ in range(e_all)]
    plan_steps: list[list[int]] = [[] for _ in range(e_all)]
    planning_s = np.zeros(e_all)
    generator_s = np.zeros(e_all)
    active = list(range(e_all))
    zero = np.zeros(3, dtype=np.float32)
    t = 0
    while t < plan_cfg.episode_steps and active:
        here = {e: state.select(e) for e in active}
        for e in active:
            gen = specs[e].generator
            if gen is not None and (not used[e] or plan_cfg.resample_omega):
                g0 = time.perf_counter()
                omegas[e] = check_omega(gen(here[e], specs[e].goal), k)
                dt = time.perf_counter() - g0
                generator_s[e] += dt
                planning_s[e] += dt
        t_plan = time.perf_counter()
        rounds = {e: mppis[e].begin() for e in active}
        for it in range(max(rounds.values())):
            todo = [e for e in active if it < rounds[e]]
            samples = [mppis[e].sample() for e in todo]
            outs = dynamics.rollouts([here[e] for e in todo], [omegas[e] for e in todo], samples)
            for e, acts, ro in zip(todo, samples, outs, strict=True):
                gpos, gmask = goal_points[e](ro.particles)
                mppis[e].update(acts, trajectory_cost(ro.positions, gmask, gpos, gmask, gamma))
        shared = (time.perf_counter() - t_plan) / len(active)
        plans = {}
        for e in active:
            plans[e] = mppis[e].plan.numpy()
            planning_s[e] += shared
            used[e].append(np.asarray(omegas[e]).copy())
            # Kept outside the timed region: a copy for the record, not part of planning.
            planned[e].append(np.array(plans[e], dtype=np.float32, copy=True))
            plan_steps[e].append(t)

        n = min(plan_cfg.replan_every, plan_cfg.episode_steps - t)
        for j in range(n):
            step = np.tile(zero, (world.batch, 1))
            for e in active:
                step[e] = plans[e][j]
            unstable = world.step(step)
            state = world.get_state()
            for e in active:
                actions[e].append(step[e].copy())
                positions[e].append(state.pos[e].copy())
                ee_path[e].append(state.ee_pos[e].copy())
                costs[e].append(task_cost(state.pos[e], goals[e], moved[e]))
            t += 1
            active = [e for e in active if not unstable[e]]
            if not active:
                break
        for e in active:
            mppis[e].shift(n)

    unstable = world.unstable()
    wall = time.perf_counter() - t_wall
    return [
        EpisodeResult(
            final_cost=float(costs[e][-1]),
            nothing_cost=float(nothing[e]),
            actions=np.asarray(actions[e], dtype=np.float32).reshape(-1, 3),
            positions=np.stack(positions[e]),
            ee_path=np.stack(ee_path[e]),
            cost_per_step=np.asarray(costs[e], dtype=np.float64),
            omegas=np.stack(used[e]),
            planning_s=float(planning_s[e]),
            generator_s=float(generator_s[e]),
            n_replans=len(used[e]),
            mppi_iterations=mppis[e].iterations,
            wall_s=wall / e_all,
            unstable=bool(unstable[e]),
            batch=e_all,
            plans=np.stack(planned[e]),
            plan_steps=np.asarray(plan_steps[e], dtype=np.int32),
        )
        for e in range(e_all)
    ]
