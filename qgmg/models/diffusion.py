"""DDPM maths for the model generator: the cosine schedule, forward noising, the training loss,
the reverse step.

Ho et al. (DDPM) with the cosine β schedule of Nichol & Dhariwal: ω ∈ {0,1} is mapped to {-1,1},
sampling uses the posterior q(x_{t-1} | x_t, x̂_0) with the fixed-small variance β̃_t and x̂_0
clipped to [-1,1]; the final sample is thresholded at 0. The network predicts either the noise ε
(``target = "eps"``, the paper's) or x_0 itself (``"x0"``): a logit ℓ per element, x̂_0 =
tanh(ℓ/2) = 2σ(ℓ) - 1, trained with binary cross-entropy against ω. For binary ω the x_0 target
is a classifier of ω given (x_t, t) at every step, so the conditioning is learned at high noise
too, where the ε loss barely depends on it. Plain tensors in, tensors out: nothing here knows
about graphs or queries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from qgmg import config


def cosine_alpha_bar(t: np.ndarray, steps: int, s: float) -> np.ndarray:
    """Closed-form ᾱ_t = f(t)/f(0), f(t) = cos²(((t/T + s)/(1 + s))·π/2) (Nichol & Dhariwal)."""
    t = np.asarray(t, dtype=np.float64)

    def f(u: np.ndarray | float) -> np.ndarray:
        return np.cos((u / steps + s) / (1.0 + s) * math.pi / 2.0) ** 2

    return f(t) / f(0.0)


@dataclass(frozen=True)
class Schedule:
    """A DDPM noise schedule; row t-1 of every (T,) tensor belongs to diffusion step t ∈ [1, T]."""

    betas: torch.Tensor  # β_t, float64
    alphas: torch.Tensor  # α_t = 1 - β_t
    alpha_bars: torch.Tensor  # ᾱ_t = Π_{i<=t} α_i (recomputed from the capped β)
    alpha_bars_prev: torch.Tensor  # ᾱ_{t-1}, with ᾱ_0 = 1
    posterior_variance: torch.Tensor  # β̃_t = (1 - ᾱ_{t-1})/(1 - ᾱ_t) β_t, fixed small (0 at t=1)

    @property
    def steps(self) -> int:
        """T, the number of diffusion steps."""
        return int(self.betas.shape[0])

    def to(self, device: torch.device | str) -> Schedule:
        """The same schedule with its tensors on ``device`` (avoids a copy per sampling step)."""
        return Schedule(*(getattr(self, f).to(device) for f in self.__dataclass_fields__))

    def at(self, name: str, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Values of schedule tensor ``name`` at steps t (B,), shaped (B, 1) like ``like``."""
        values: torch.Tensor = getattr(self, name)
        return values.to(like.device)[t - 1].to(like.dtype).unsqueeze(-1)


def cosine_schedule(steps: int, s: float = 0.008, beta_max: float = 0.999) -> Schedule:
    """β_t = min(1 - ᾱ_t/ᾱ_{t-1}, beta_max) from the closed-form cosine ᾱ, t = 1..T."""
    if int(steps) != steps or steps < 1:
        raise ValueError(f"diffusion steps must be an integer >= 1, got {steps!r}")
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"cosine offset s must be in [0, 1], got {s}")
    if not 0.0 < beta_max < 1.0:
        raise ValueError(f"beta_max must be in (0, 1), got {beta_max}")
    ab = cosine_alpha_bar(np.arange(steps + 1), steps, s)
    betas = np.minimum(1.0 - ab[1:] / ab[:-1], beta_max)
    alphas = 1.0 - betas
    alpha_bars = np.cumprod(alphas)
    prev = np.concatenate([[1.0], alpha_bars[:-1]])
    post_var = (1.0 - prev) / (1.0 - alpha_bars) * betas
    t64 = [
        torch.tensor(a, dtype=torch.float64) for a in (betas, alphas, alpha_bars, prev, post_var)
    ]
    return Schedule(*t64)


def respace(sched: Schedule, steps: int) -> tuple[Schedule, torch.Tensor]:
    """A reverse chain over ``steps`` of the T steps (Nichol & Dhariwal's respacing).

    Keeps T, evenly spaced steps below it and (from 2 steps on) step 1. The kept steps' ᾱ are
    the trained schedule's and the β that join them follow from those (β'_i = 1 -
    ᾱ_{t_i}/ᾱ_{t_{i-1}}), so a model trained on all T steps samples from the same marginals in
    fewer network calls. Returns the respaced schedule (row i-1 for reverse step i) and the
    trained step t_i (steps,) int64 that the network sees at each; ``steps`` >= T (or 0) is the
    whole chain, unchanged.
    """
    t_all = sched.steps
    if int(steps) != steps or steps < 0:
        raise ValueError(f"sampling steps must be an integer >= 0 (0 = all), got {steps!r}")
    if steps == 0 or steps >= t_all:
        return sched, torch.arange(1, t_all + 1, dtype=torch.int64)
    kept = np.unique(np.round(np.linspace(t_all, 1, int(steps))).astype(np.int64))
    alpha_bars = sched.alpha_bars.cpu().numpy()[kept - 1]
    prev = np.concatenate([[1.0], alpha_bars[:-1]])
    betas = 1.0 - alpha_bars / prev
    post_var = (1.0 - prev) / (1.0 - alpha_bars) * betas
    t64 = [
        torch.tensor(a, dtype=torch.float64)
        for a in (betas, 1.0 - betas, alpha_bars, prev, post_var)
    ]
    return Schedule(*t64), torch.from_numpy(kept)


def schedule_from_config(cfg: config.GeneratorConfig) -> Schedule:
    """The cosine schedule named by a ``GeneratorConfig``."""
    return cosine_schedule(cfg.diffusion_steps, cfg.cosine_s, cfg.beta_max)


def _check_steps(sched: Schedule, t: torch.Tensor, rows: int) -> None:
    if t.dtype != torch.int64 or t.shape != (rows,):
        raise ValueError(f"t must be an int64 tensor of shape ({rows},), got {t.dtype} {t.shape}")
    if rows and (int(t.min()) < 1 or int(t.max()) > sched.steps):
        raise ValueError(f"diffusion steps t must lie in [1, {sched.steps}]")


def q_sample(
    sched: Schedule, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """Forward noising x_t = √ᾱ_t x_0 + √(1 - ᾱ_t) ε, a draw of q(x_t | x_0); x0 (B, K), t (B,)."""
    if noise.shape != x0.shape or x0.ndim != 2:
        raise ValueError(f"x0 and noise must both be (B, K), got {x0.shape} and {noise.shape}")
    _check_steps(sched, t, x0.shape[0])
    ab = sched.at("alpha_bars", t, x0)
    return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise


TARGETS = ("eps", "x0")  # what the network predicts: the noise (paper) or the clean sample


def check_target(target: str) -> str:
    """``target`` if it is one of ``TARGETS``; ValueError naming them otherwise."""
    if target not in TARGETS:
        raise ValueError(f"generator.target must be one of {TARGETS}, got {target!r}")
    return target


def diffusion_loss(
    net: torch.nn.Module,
    schedule: Schedule,
    batch: Any,
    x0: torch.Tensor,
    t: torch.Tensor,
    noise: torch.Tensor,
    target: str = "eps",
) -> torch.Tensor:
    """The training loss over a batch, per element: for ``target`` "eps" the simplified DDPM
    loss mean ||ε - ε_θ(x_t, s_1, s_G, t)||², for "x0" the binary cross-entropy of the
    network's logits against ω = (x_0 + 1)/2. ``batch`` is whatever ``net`` reads beside
    (x_t, t)."""
    x_t = q_sample(schedule, x0, t, noise)
    out = net(x_t, t, batch)
    if check_target(target) == "x0":
        return torch.nn.functional.binary_cross_entropy_with_logits(out, (x0 + 1.0) / 2.0)
    return torch.mean((out - noise) ** 2)


def output_x0(
    sched: Schedule, x_t: torch.Tensor, t: torch.Tensor, out: torch.Tensor, target: str
) -> torch.Tensor:
    """The clean sample x̂_0 a network output implies: from a noise prediction ("eps") or a
    logit ("x0": tanh(ℓ/2), inside [-1, 1])."""
    if check_target(target) == "x0":
        return torch.tanh(out / 2.0)
    return predict_x0(sched, x_t, t, out)


def predict_x0(
    sched: Schedule, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor
) -> torch.Tensor:
    """x̂_0 = (x_t - √(1 - ᾱ_t) ε̂) / √ᾱ_t, the clean sample implied by a noise prediction."""
    ab = sched.at("alpha_bars", t, x_t)
    return (x_t - (1.0 - ab).sqrt() * eps) / ab.sqrt()


def posterior_step(
    sched: Schedule,
    x_t: torch.Tensor,
    t: torch.Tensor,
    eps: torch.Tensor,
    noise: torch.Tensor,
    clip: bool = True,
) -> torch.Tensor:
    """One DDPM reverse step: x_{t-1} = μ̃_t(x_t, x̂_0) + √β̃_t · noise, x̂_0 optionally clipped.

    Without clipping this equals the paper's update (1/√α_t)(x_t - β_t/√(1-ᾱ_t) ε̂) + σ_t x.
    """
    if x_t.shape != eps.shape:
        raise ValueError(f"x_t and eps must both be (B, K), got {x_t.shape} and {eps.shape}")
    _check_steps(sched, t, x_t.shape[0])
    x0 = predict_x0(sched, x_t, t, eps)
    return posterior_from_x0(sched, x_t, t, x0.clamp(-1.0, 1.0) if clip else x0, noise)


def posterior_from_x0(
    sched: Schedule, x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """A draw of the posterior q(x_{t-1} | x_t, x̂_0): μ̃_t(x_t, x̂_0) + √β̃_t · noise."""
    if x_t.shape != x0.shape or x_t.shape != noise.shape or x_t.ndim != 2:
        raise ValueError(
            f"x_t, x0 and noise must all be (B, K), got {x_t.shape}, {x0.shape}, {noise.shape}"
        )
    _check_steps(sched, t, x_t.shape[0])
    beta = sched.at("betas", t, x_t)
    ab = sched.at("alpha_bars", t, x_t)
    ab_prev = sched.at("alpha_bars_prev", t, x_t)
    alpha = sched.at("alphas", t, x_t)
    mean = (ab_prev.sqrt() * beta / (1.0 - ab)) * x0 + (
        alpha.sqrt() * (1.0 - ab_prev) / (1.0 - ab)
    ) * x_t
    var = sched.at("posterior_variance", t, x_t)
    return mean + var.sqrt() * noise


def to_signed(omega: np.ndarray | torch.Tensor) -> torch.Tensor:
    """ω ∈ {0,1} -> x_0 = 2ω - 1 ∈ {-1,1} as float32."""
    return torch.as_tensor(np.asarray(omega), dtype=torch.float32) * 2.0 - 1.0


def to_binary(x: torch.Tensor) -> np.ndarray:
    """A denoised sample thresholded at 0 -> ω as int8 (x > 0 means full resolution)."""
    return (x > 0).to(torch.int8).cpu().numpy()


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of integer steps t (B,): [sin(t·f_i), cos(t·f_i)]."""
    if dim < 2 or dim % 2:
        raise ValueError(f"the timestep embedding size must be even and >= 2, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)
    args = t.to(torch.float32).unsqueeze(-1) * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)
