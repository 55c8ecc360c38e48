"""DDPM maths (``qgmg.models.diffusion``): the cosine schedule, forward noising, the reverse
step, respacing, the timestep embedding and the training loss."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from qgmg.models.diffusion import (
    cosine_schedule,
    diffusion_loss,
    output_x0,
    posterior_from_x0,
    posterior_step,
    predict_x0,
    q_sample,
    respace,
    timestep_embedding,
    to_signed,
)


def test_cosine_schedule_matches_closed_form():
    steps, s, cap = 100, 0.008, 0.999
    sched = cosine_schedule(steps, s, cap)

    def abar(t):
        return (
            math.cos((t / steps + s) / (1 + s) * math.pi / 2) ** 2
            / math.cos(s / (1 + s) * math.pi / 2) ** 2
        )

    want_beta = [min(1 - abar(t) / abar(t - 1), cap) for t in range(1, steps + 1)]
    np.testing.assert_allclose(sched.betas.numpy(), want_beta, rtol=1e-12, atol=1e-15)
    assert sched.betas[-1] == pytest.approx(cap)  # ᾱ_T = 0 would make β_T = 1: capped
    assert (sched.betas[:-1] < cap).all() and (sched.betas > 0).all()
    # Uncapped steps telescope back to the closed form; the capped last step leaves ᾱ_T > 0.
    want_ab = [abar(t) for t in range(1, steps)]
    np.testing.assert_allclose(sched.alpha_bars[:-1].numpy(), want_ab, rtol=1e-9, atol=1e-12)
    assert 0 < float(sched.alpha_bars[-1]) < 1e-4
    assert (torch.diff(sched.alpha_bars) < 0).all()
    assert float(sched.posterior_variance[0]) == 0.0  # the last reverse step adds no noise


def test_forward_noising_matches_q_in_mean_and_variance():
    sched = cosine_schedule(100)
    gen = torch.Generator().manual_seed(0)
    x0 = to_signed(np.array([1, 0, 1, 1, 0, 0, 1, 0]))
    n = 100_000
    for step in (1, 10, 50, 90, 100):
        t = torch.full((n,), step, dtype=torch.int64)
        noise = torch.randn(n, 8, generator=gen)
        x = q_sample(sched, x0.expand(n, -1), t, noise).double()
        ab = float(sched.alpha_bars[step - 1])
        np.testing.assert_allclose(x.mean(0).numpy(), math.sqrt(ab) * x0.numpy(), atol=0.012)
        np.testing.assert_allclose(x.var(0).numpy(), np.full(8, 1 - ab), rtol=0.03, atol=2e-5)


def test_posterior_step_without_clipping_is_the_papers_update():
    sched = cosine_schedule(50)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(64, 8, generator=gen)
    eps = torch.randn(64, 8, generator=gen)
    z = torch.randn(64, 8, generator=gen)
    t = torch.randint(2, 51, (64,), generator=gen)
    got = posterior_step(sched, x, t, eps, z, clip=False)
    a = sched.alphas[t - 1].float()[:, None]
    b = sched.betas[t - 1].float()[:, None]
    ab = sched.alpha_bars[t - 1].float()[:, None]
    sigma = sched.posterior_variance[t - 1].float().sqrt()[:, None]
    want = (x - b / (1 - ab).sqrt() * eps) / a.sqrt() + sigma * z
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_a_respaced_chain_keeps_the_trained_marginals_in_fewer_steps():
    sched = cosine_schedule(50)
    short, trained = respace(sched, 10)
    t = trained.numpy()
    assert short.steps == 10 and t[0] == 1 and t[-1] == 50 and (np.diff(t) > 0).all()
    # Each kept step has the trained ᾱ, and the new β telescope back to it.
    np.testing.assert_allclose(short.alpha_bars.numpy(), sched.alpha_bars.numpy()[t - 1])
    np.testing.assert_allclose(torch.cumprod(short.alphas, 0).numpy(), short.alpha_bars.numpy())
    assert float(short.posterior_variance[0]) == 0.0  # the last reverse step adds no noise
    assert (short.betas[1:] > sched.betas[t[1:] - 1]).all()  # each spans several trained steps
    assert float(short.alpha_bars[-1]) > 0  # still not pure noise: every step stays invertible
    one, at = respace(sched, 1)  # one step: x̂_0 straight from pure noise
    assert at.tolist() == [50] and float(one.posterior_variance[0]) == 0.0
    for whole in (0, 50, 80):
        same, steps = respace(sched, whole)
        assert same is sched and steps.tolist() == list(range(1, 51))
    with pytest.raises(ValueError, match=r"integer >= 0 \(0 = all\)"):
        respace(sched, -1)


def test_timestep_embedding_is_distinct_per_step():
    emb = timestep_embedding(torch.arange(1, 101), 32)
    assert emb.shape == (100, 32)
    d = torch.cdist(emb, emb) + torch.eye(100) * 10
    assert float(d.min()) > 1e-3
    with pytest.raises(ValueError, match="even"):
        timestep_embedding(torch.arange(3), 7)


class _Denoiser(nn.Module):
    """ε_θ that predicts a fixed fraction of the true noise it is handed (via ``batch``)."""

    def __init__(self, frac: float) -> None:
        super().__init__()
        self.frac = frac

    def forward(self, x_t, t, batch):
        return self.frac * batch


def test_diffusion_loss_is_the_mean_squared_noise_error():
    sched = cosine_schedule(20)
    gen = torch.Generator().manual_seed(2)
    x0 = to_signed(np.random.default_rng(0).integers(0, 2, (32, 8)))
    noise = torch.randn(32, 8, generator=gen)
    t = torch.randint(1, 21, (32,), generator=gen)
    exact = diffusion_loss(_Denoiser(1.0), sched, noise, x0, t, noise)
    assert float(exact) == 0.0  # the true noise predicted: no loss
    half = diffusion_loss(_Denoiser(0.5), sched, noise, x0, t, noise)
    torch.testing.assert_close(half, torch.mean((0.5 * noise) ** 2))
    with pytest.raises(ValueError, match=r"diffusion steps t must lie in \[1, 20\]"):
        diffusion_loss(_Denoiser(1.0), sched, noise, x0, t + 20, noise)


def test_x0_target_loss_is_the_cross_entropy_of_logits_against_omega():
    sched = cosine_schedule(20)
    gen = torch.Generator().manual_seed(3)
    omega = np.random.default_rng(1).integers(0, 2, (32, 8))
    x0 = to_signed(omega)
    noise = torch.randn(32, 8, generator=gen)
    t = torch.randint(1, 21, (32,), generator=gen)
    sure = diffusion_loss(_Denoiser(1.0), sched, 30.0 * x0, x0, t, noise, target="x0")
    assert float(sure) < 1e-10  # confident logits of the right sign: no loss
    blind = diffusion_loss(_Denoiser(0.0), sched, x0, x0, t, noise, target="x0")
    assert float(blind) == pytest.approx(math.log(2), rel=1e-6)  # logit 0 is a coin flip
    wrong = diffusion_loss(_Denoiser(1.0), sched, -4.0 * x0, x0, t, noise, target="x0")
    assert float(wrong) == pytest.approx(4.0 + math.log1p(math.exp(-4.0)), rel=1e-5)
    with pytest.raises(ValueError, match="generator.target must be one of"):
        diffusion_loss(_Denoiser(1.0), sched, noise, x0, t, noise, target="v")


def test_x0_from_either_target_and_the_step_it_drives():
    sched = cosine_schedule(30)
    gen = torch.Generator().manual_seed(4)
    x_t = torch.randn(16, 8, generator=gen)
    t = torch.randint(1, 31, (16,), generator=gen)
    out = torch.randn(16, 8, generator=gen) * 3
    from_eps = output_x0(sched, x_t, t, out, "eps")
    torch.testing.assert_close(from_eps, predict_x0(sched, x_t, t, out))
    from_logit = output_x0(sched, x_t, t, out, "x0")
    torch.testing.assert_close(from_logit, 2 * torch.sigmoid(out) - 1)
    assert from_logit.abs().max() < 1  # a logit's x̂_0 needs no clip
    # The ε step is the x̂_0 step on the x̂_0 that ε implies (clipped).
    z = torch.randn(16, 8, generator=gen)
    torch.testing.assert_close(
        posterior_step(sched, x_t, t, out, z),
        posterior_from_x0(sched, x_t, t, from_eps.clamp(-1, 1), z),
    )
