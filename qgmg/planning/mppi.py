"""Model Predictive Path Integral control over end-effector displacement sequences.

In the style of UM-ARM-Lab/pytorch_mppi: every option is resolved when the planner is built, and
each refinement iteration is one batched evaluation of all samples (the caller's ``evaluate`` does
one dynamics rollout for the whole batch). Sample 0 is always the current plan itself, so the
plan's own cost is in every weighted average and one unlucky draw cannot pull it far away.
The control-cost term of Williams et al. (lambda * u^T Sigma^-1 eps) is left out: the paper
states no action penalty, and its task is reaching a goal shape, not saving effort.

Three options after iCEM (Pinneri et al., CoRL 2020) make a rollout count for more; all are off in
the paper's MPPI: time-correlated noise (power spectrum ~ 1/f^beta along the horizon: smooth
pushes instead of jitter that cancels out), elites (the best samples of an iteration enter the
next one, and, shifted with the plan, the next replan) and a noise scale that decays over a plan's
iterations (wide first, fine after).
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
    noise_beta: float = 0.0  # colored noise exponent: PSD ~ 1/f^beta along the horizon (0 white)
    elites: int = 0  # best samples carried into the next iteration and the next replan
    noise_decay: float = 1.0  # noise std of a plan's i-th iteration: std * noise_decay^i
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
            noise_beta=plan.noise_beta,
            elites=plan.elites,
            noise_decay=plan.noise_decay,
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
        if not 0.0 <= self.noise_beta <= 4.0:
            raise ValueError(f"MPPIOptions.noise_beta must be in [0, 4], got {self.noise_beta}")
        if not 0 <= self.elites < self.samples:
            raise ValueError(
                f"MPPIOptions.elites must be in [0, samples - 1 = {self.samples - 1}] (sample 0 "
                f"is the plan), got {self.elites}"
            )
        if not 0.0 < self.noise_decay <= 1.0:
            raise ValueError(f"MPPIOptions.noise_decay must be in (0, 1], got {self.noise_decay}")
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


def colored_weights(horizon: int, beta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The spectrum of noise with power ~ 1/f^beta along ``horizon`` steps, for
    ``colored_noise``: the (F, 2) share of each rfft frequency's variance in its real and
    imaginary parts, and the (F,) amplitudes, scaled so that every step has unit variance;
    beta = 0 is white noise exactly. The zero frequency gets the lowest one's amplitude
    (1/f^beta is infinite there). Computed once per planner, not per draw."""
    n = horizon // 2 + 1
    f = torch.arange(n, dtype=torch.float64)
    f[0] = 1.0
    amp = f ** (-beta / 2.0)
    # Var(x_t) of an orthonormal inverse rfft with E|X_k|^2 = amp_k^2: (1/H) sum over all H
    # frequencies, the interior ones counted twice (their conjugate mirror), 0 (and H/2) once.
    interior = torch.ones(n, dtype=torch.bool)
    interior[0] = False
    if horizon % 2 == 0:
        interior[-1] = False
    one = torch.ones(n, dtype=torch.float64)
    twice = torch.where(interior, 2.0 * one, one)
    amp = amp / torch.sqrt((twice * amp.square()).sum() / horizon)
    # E|X_k|^2 = 1 before the amplitude: the real and imaginary parts share it, except at 0
    # (and at H/2 for even H), which are real.
    half = 0.5**0.5 * one
    parts = torch.stack([torch.where(interior, half, one), torch.where(interior, half, 0 * one)], 1)
    return parts, amp


def white_noise(gen: torch.Generator, shape: tuple, dtype: torch.dtype, _w) -> torch.Tensor:
    """Independent N(0, 1) draws of ``shape`` (S, H, A)."""
    return torch.randn(shape, generator=gen, dtype=dtype)


def colored_noise(
    gen: torch.Generator,
    shape: tuple,
    dtype: torch.dtype,
    spectrum: tuple[torch.Tensor, torch.Tensor],
) -> torch.Tensor:
    """Unit-variance Gaussian noise of ``shape`` (S, H, A), correlated along H with ``spectrum``
    (``colored_weights``): each (sample, axis) is an inverse rfft of weighted complex Gaussians."""
    s, h, a = shape
    parts, amp = spectrum
    z = torch.randn((s, a, len(amp), 2), generator=gen, dtype=torch.float64) * parts
    spec = torch.complex(z[..., 0], z[..., 1]) * amp
    x = torch.fft.irfft(spec, n=h, dim=-1, norm="ortho")  # (S, A, H)
    return x.transpose(1, 2).to(dtype).contiguous()


def best_samples(actions: torch.Tensor, costs: torch.Tensor, n: int) -> torch.Tensor:
    """The ``n`` samples of lowest finite cost (a failed rollout is no elite; ties: lower index)."""
    finite = torch.isfinite(costs)
    order = torch.argsort(torch.where(finite, costs, torch.inf), stable=True)
    return actions[order[: min(n, int(finite.sum()))]].clone()


def no_samples(actions: torch.Tensor, _costs: torch.Tensor, _n: int) -> torch.Tensor:
    """No elites (elites = 0: white MPPI as written)."""
    return actions[:0]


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
        # White MPPI draws exactly what it always drew (torch.randn of the whole batch).
        self._noise = colored_noise if options.noise_beta > 0 else white_noise
        self._spectrum = (
            colored_weights(options.horizon, options.noise_beta) if options.noise_beta > 0 else None
        )
        self._decay = float(options.noise_decay)
        self._n_elites = int(options.elites)
        self._elites_of = best_samples if options.elites else no_samples
        self.plan = torch.zeros(options.horizon, options.action_dim, dtype=dtype)
        self.elites = torch.zeros(0, *self.plan.shape, dtype=dtype)  # (n, H, A): none when cold
        self.iterations = 0  # refinement iterations run so far (each = one batched evaluation)
        self.last_costs: torch.Tensor | None = None
        self.last_weights: torch.Tensor | None = None
        self._warm = False
        self._round = 0  # iterations of the current plan so far (the noise decays over them)

    def reset(self, seed: int | None = None) -> None:
        """Zero plan, no elites, cold start; optionally reseed the sampler."""
        self.plan.zero_()
        self.elites = self.elites[:0]
        self._warm = False
        self.iterations = 0
        self._round = 0
        if seed is not None:
            self._gen.manual_seed(int(seed))

    def sample(self) -> torch.Tensor:
        """S action sequences around the plan, clipped to the bounds; sample 0 is the plan, the
        next ones the carried elites (if any), the rest the plan plus noise."""
        std = self._std * self._decay**self._round
        noise = self._noise(self._gen, self._shape, self.dtype, self._spectrum) * std
        noise[0] = 0.0
        out = (self.plan + noise).clamp_(-self.options.max_action, self.options.max_action)
        out[1 : 1 + len(self.elites)] = self.elites
        return out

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
        self._round += 1
        self.elites = self._elites_of(actions, costs, self._n_elites)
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
        self._round = 0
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
            self.elites = self.elites[:0]
            return
        self.plan = torch.roll(self.plan, -n, dims=0)
        self._fill(self.plan, n)
        # The elites move with the plan: what they still hold of the future is kept.
        self.elites = torch.roll(self.elites, -n, dims=1)
        for elite in self.elites:
            self._fill(elite, n)
