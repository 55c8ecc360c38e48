"""Model Predictive Path Integral control over end-effector displacement sequences.

In the style of UM-ARM-Lab/pytorch_mppi: every option is resolved when the planner is built, and
each refinement iteration is one batched evaluation of all samples (the caller's ``evaluate`` does
one dynamics rollout for the whole batch). Sample 0 is always the current plan itself, so the
plan's own cost is in every weighted average and one unlucky draw cannot pull it far away.
The control-cost term of Williams et al. (lambda * u^T Sigma^-1 eps) is left out: the paper
states no action penalty, and its task is reaching a goal shape, not saving effort.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from qgmg.config import PlanConfig

Evaluate = Callable[[torch.Tensor], torch.Tensor]
"""Maps sampled action sequences (S, H, A) to trajectory costs (S,)."""


@dataclass(frozen=True)
class MPPIOptions:
    """Everything MPPI needs, resolved once (see ``from_config`` for the paper's table)."""

    horizon: int
    samples: int
    noise_var: float  # per-axis variance of the displacement noise (m^2)
    temperature: float  # lambda
    max_action: float  # per-axis bound of every action (m)
    iters_first: int  # refinement iterations of the first plan of an episode
    iters_after: int  # ... of every later (warm-started) plan
    cost_scale: str = "none"  # "none": softmax(-c/lambda); "range": c divided by its spread first
    warm_fill: str = "zero"  # what enters the plan's tail when it is shifted: "zero" | "repeat"
    action_dim: int = 3

    @classmethod
    def from_config(cls, plan: PlanConfig, max_action: float) -> MPPIOptions:
        """Options from the plan config; ``max_action`` is ``SimConfig.max_action``."""
        return cls(
            horizon=plan.horizon,
            samples=plan.samples,
            noise_var=plan.noise_var,
            temperature=plan.temperature,
            max_action=max_action,
            iters_first=plan.iters_first,
            iters_after=plan.iters_after,
            cost_scale=plan.cost_scale,
            warm_fill=plan.warm_fill,
        )

    def validate(self) -> MPPIOptions:
        """Raise ValueError naming the first bad option, else return self."""
        for name in ("horizon", "samples", "iters_first", "iters_after", "action_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"MPPIOptions.{name} must be >= 1, got {getattr(self, name)}")
        if not self.noise_var >= 0:
            raise ValueError(f"MPPIOptions.noise_var must be >= 0, got {self.noise_var}")
        if not self.temperature > 0:
            raise ValueError(f"MPPIOptions.temperature must be > 0, got {self.temperature}")
        if not self.max_action > 0:
            raise ValueError(f"MPPIOptions.max_action must be > 0, got {self.max_action}")
        if self.cost_scale not in _SCALES:
            raise ValueError(f"MPPIOptions.cost_scale must be one of {sorted(_SCALES)}")
        if self.warm_fill not in _FILLS:
            raise ValueError(f"MPPIOptions.warm_fill must be one of {sorted(_FILLS)}")
        return self


_RELATIVE_SPREAD_FLOOR = 1e-6  # cost spreads below this fraction of the cost are float noise


def unit_scale(costs: torch.Tensor) -> torch.Tensor:
    """Temperature scale 1: weights = softmax(-c / lambda) (cost_scale="none")."""
    return costs.new_ones(())


def range_scale(costs: torch.Tensor) -> torch.Tensor:
    """Temperature scale = the costs' spread (cost_scale="range")."""
    # Costs of different graph resolutions differ by orders of magnitude (c_plan sums over
    # vertices); dividing by the batch's spread makes lambda mean the same thing for all of them.
    # A spread at rounding level (every sample costs the same: no contact yet) is no signal;
    # dividing by it would amplify noise, so lambda is then absolute and the weights ~uniform.
    spread = costs.max() - costs.min()
    floor = _RELATIVE_SPREAD_FLOOR * costs.abs().max()
    return torch.where(spread > floor, spread, torch.ones_like(spread))


def _fill_zero(plan: torch.Tensor, n: int) -> None:
    plan[-n:] = 0.0


def _fill_repeat(plan: torch.Tensor, n: int) -> None:
    plan[-n:] = plan[-n - 1]  # the last planned action (shift keeps n < horizon)


_SCALES = {"none": unit_scale, "range": range_scale}
_FILLS = {"zero": _fill_zero, "repeat": _fill_repeat}


def mppi_weights(
    costs: torch.Tensor,
    temperature: float,
    scale: Callable[[torch.Tensor], torch.Tensor] = unit_scale,
) -> torch.Tensor:
    """softmax(-(c - min c) / (lambda * scale(c))) over samples; non-finite costs get weight 0.

    ``scale`` sees only the finite costs. When no cost is finite every weight goes to sample 0
    (the current plan), which keeps it.
    """
    finite = torch.isfinite(costs)
    if not bool(finite.any()):
        w = torch.zeros_like(costs)
        w[0] = 1.0
        return w
    ok = costs[finite]
    c = torch.where(finite, costs, torch.full_like(costs, float("inf")))
    return torch.softmax(-(c - ok.min()) / (temperature * scale(ok)), dim=0)


class MPPI:
    """MPPI planner over (H, A) action sequences with warm starts between replans."""

    def __init__(self, options: MPPIOptions, seed: int = 0, dtype: torch.dtype = torch.float32):
        self.options = options.validate()
        self.dtype = dtype
        self._std = float(options.noise_var) ** 0.5
        self._scale = _SCALES[options.cost_scale]
        self._fill = _FILLS[options.warm_fill]
        self._shape = (options.samples, options.horizon, options.action_dim)
        self._gen = torch.Generator().manual_seed(int(seed))
        self.plan = torch.zeros(options.horizon, options.action_dim, dtype=dtype)
        self.iterations = 0  # refinement iterations run so far (each = one batched evaluation)
        self.last_costs: torch.Tensor | None = None
        self.last_weights: torch.Tensor | None = None
        self._warm = False

    def reset(self, seed: int | None = None) -> None:
        """Zero plan, cold start; optionally reseed the sampler."""
        self.plan.zero_()
        self._warm = False
        self.iterations = 0
        if seed is not None:
            self._gen.manual_seed(int(seed))

    def sample(self) -> torch.Tensor:
        """S action sequences around the plan, clipped to the bounds; sample 0 is the plan."""
        noise = torch.randn(self._shape, generator=self._gen, dtype=self.dtype) * self._std
        noise[0] = 0.0
        return (self.plan + noise).clamp_(-self.options.max_action, self.options.max_action)

    def update(self, actions: torch.Tensor, costs: torch.Tensor) -> torch.Tensor:
        """One MPPI update from ``actions`` (drawn by ``sample``) and their costs (S,); returns
        the new plan. ``refine`` is sample -> evaluate -> update; a caller that evaluates many
        planners' samples together (lockstep episodes) calls the two halves itself."""
        s = self.options.samples
        if costs.shape != (s,):
            raise ValueError(f"evaluate returned shape {tuple(costs.shape)}, expected ({s},)")
        costs = costs.detach().to(self.dtype)
        w = mppi_weights(costs, self.options.temperature, self._scale)
        # Weighted mean of the clipped samples = plan + sum_k w_k * (effective noise)_k, and
        # stays inside the bounds because it is a convex combination of bounded sequences.
        self.plan = torch.einsum("s,sha->ha", w, actions)
        self.last_costs, self.last_weights = costs, w
        self.iterations += 1
        return self.plan

    def refine(self, evaluate: Evaluate, iterations: int) -> torch.Tensor:
        """Run ``iterations`` MPPI updates of the plan; returns the new plan (H, A)."""
        for _ in range(iterations):
            actions = self.sample()
            self.update(actions, evaluate(actions))
        return self.plan.clone()

    def begin(self) -> int:
        """Start a plan for the current state: how many refinements it gets (iters_first cold,
        iters_after once warm)."""
        n = self.options.iters_after if self._warm else self.options.iters_first
        self._warm = True
        return n

    def command(self, evaluate: Evaluate) -> torch.Tensor:
        """The plan for the current state: iters_first refinements cold, iters_after when warm."""
        return self.refine(evaluate, self.begin())

    def shift(self, n: int) -> None:
        """Warm start after executing ``n`` actions: drop them and fill the tail (zero/repeat)."""
        h = self.options.horizon
        if n < 0:
            raise ValueError(f"shift: n must be >= 0, got {n}")
        if n == 0:
            return
        if n >= h:
            self.plan.zero_()
            return
        self.plan = torch.roll(self.plan, -n, dims=0)
        self._fill(self.plan, n)
