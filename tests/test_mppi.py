"""MPPI on an analytic point mass (x_{t+1} = x_t + a_t, quadratic cost)."""

import dataclasses

import numpy as np
import pytest
import torch

from qgmg import config
from qgmg.planning.cost import discount_weights
from qgmg.planning.mppi import (
    MPPI,
    MPPIOptions,
    colored_noise,
    colored_weights,
    mppi_weights,
    range_scale,
    unit_scale,
)

OPTS = MPPIOptions(
    horizon=8,
    samples=32,
    noise_var=3.6e-5,
    temperature=0.1,
    max_action=0.02,
    iters_first=5,
    iters_after=3,
    cost_scale="range",
)
GOAL = torch.tensor([0.08, -0.05, 0.03])


def _point_mass_cost(x: torch.Tensor, horizon: int):
    w = discount_weights(horizon, 0.95)
    calls = []

    def evaluate(actions: torch.Tensor) -> torch.Tensor:
        calls.append(actions.shape)
        traj = x + torch.cumsum(actions, dim=1)  # (S, H, 3)
        return (w * (traj - GOAL).square().sum(-1)).sum(-1)

    return evaluate, calls


def _closed_loop(opts: MPPIOptions, seed: int, steps: int = 40, replan: int = 2):
    mppi = MPPI(opts, seed=seed)
    x = torch.zeros(3)
    executed = []
    n_calls = 0
    for _ in range(0, steps, replan):
        evaluate, calls = _point_mass_cost(x, opts.horizon)
        plan = mppi.command(evaluate)
        n_calls += len(calls)
        assert all(c == (opts.samples, opts.horizon, 3) for c in calls)  # one batched call each
        for a in plan[:replan]:
            x = x + a
            executed.append(a)
        mppi.shift(replan)
    return x, torch.stack(executed), n_calls


@pytest.mark.parametrize("scale,temp", [("range", 0.1), ("none", 1e-3)])
def test_point_mass_reaches_goal(scale, temp):
    opts = dataclasses.replace(OPTS, cost_scale=scale, temperature=temp)
    x, actions, n_calls = _closed_loop(opts, seed=0)
    assert float(GOAL.norm()) > 0.09  # starts ~10 cm (>= 5 steps at the bound) away
    assert float((x - GOAL).norm()) < 0.01
    assert float(actions.abs().max()) <= opts.max_action + 1e-7  # bounds respected
    assert n_calls == 5 + 19 * 3  # iters_first once, iters_after for every warm replan


def test_deterministic_with_seed():
    a = _closed_loop(OPTS, seed=3)[1]
    b = _closed_loop(OPTS, seed=3)[1]
    c = _closed_loop(OPTS, seed=4)[1]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_weights_sum_to_one_and_favour_low_cost():
    mppi = MPPI(OPTS, seed=0)
    evaluate, _ = _point_mass_cost(torch.zeros(3), OPTS.horizon)
    mppi.command(evaluate)
    w, c = mppi.last_weights, mppi.last_costs
    assert w.shape == (OPTS.samples,)
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-6)
    assert int(w.argmax()) == int(c.argmin())
    assert bool((w >= 0).all())


def test_weights_handle_nonfinite_and_flat_costs():
    c = torch.tensor([1.0, float("nan"), 0.5, float("inf")])
    for scale in (unit_scale, range_scale):
        w = mppi_weights(c, 0.1, scale)
        assert float(w.sum()) == pytest.approx(1.0)
        assert float(w[1]) == 0.0 and float(w[3]) == 0.0
        assert float(w[2]) > float(w[0]) > 0.0
    flat = mppi_weights(torch.full((4,), 2.0), 0.1, range_scale)
    assert flat.tolist() == pytest.approx([0.25] * 4)
    dead = mppi_weights(torch.full((3,), float("nan")), 0.1)
    assert dead.tolist() == [1.0, 0.0, 0.0]  # keep the current plan


def test_sample_zero_is_the_plan_and_samples_are_clipped():
    mppi = MPPI(dataclasses.replace(OPTS, noise_var=1.0), seed=0)
    mppi.plan[:] = 0.01
    s = mppi.sample()
    assert torch.equal(s[0], mppi.plan)
    assert float(s.abs().max()) == pytest.approx(OPTS.max_action)


def test_shift_warm_start_fills_tail():
    for fill, tail in [("zero", 0.0), ("repeat", 7.0)]:
        mppi = MPPI(dataclasses.replace(OPTS, warm_fill=fill), seed=0)
        mppi.plan = torch.arange(8, dtype=torch.float32)[:, None].repeat(1, 3)
        mppi.shift(3)
        assert mppi.plan[:, 0].tolist() == [3, 4, 5, 6, 7, tail, tail, tail]


def test_options_from_config_and_validation():
    cfg = config.preset("paper")
    opts = MPPIOptions.from_config(cfg.plan, cfg.sim.max_action)
    assert (opts.horizon, opts.samples, opts.iters_first, opts.iters_after) == (32, 64, 5, 3)
    assert opts.noise_var == pytest.approx(3.6e-5)
    with pytest.raises(ValueError, match="temperature"):
        MPPI(dataclasses.replace(opts, temperature=0.0))
    with pytest.raises(ValueError, match="cost_scale"):
        MPPI(dataclasses.replace(opts, cost_scale="bogus"))
    mppi = MPPI(OPTS)
    with pytest.raises(ValueError, match="expected \\(32,\\)"):
        mppi.refine(lambda a: torch.zeros(3), 1)


# --------------------------------------------------------------------------------------------
# One update pinned to an independently computed weighted mean; reset / shift edge cases; a
# double integrator (momentum) that a planner without real weighting or warm starts overshoots.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("scale", "lam"), [("none", 0.2), ("range", 0.05)])
def test_one_update_is_the_softmax_weighted_mean_of_its_samples(scale, lam):
    std = 0.01
    # max_action far beyond the noise: no sample is clipped
    opts = dataclasses.replace(OPTS, horizon=4, samples=2048, noise_var=std**2, max_action=1.0)
    opts = dataclasses.replace(opts, temperature=lam, cost_scale=scale, iters_first=1)
    mppi = MPPI(opts, seed=11)
    start = torch.tensor([[0.01, -0.02, 0.0]] * 4) * torch.arange(1, 5)[:, None]
    mppi.plan = start.clone()
    target = torch.tensor([0.02, 0.01, -0.01])
    seen = []

    def evaluate(actions: torch.Tensor) -> torch.Tensor:
        seen.append(actions.clone())
        # ~ a few lambda of spread between samples: the weights are neither uniform nor one-hot
        return ((actions - target) ** 2).sum((1, 2)) / (2 * std**2) * 0.05

    new = mppi.refine(evaluate, 1)
    (actions,) = seen
    a = actions.double().numpy()
    c = evaluate(actions).double().numpy()
    # The noise: sample 0 is the plan itself, the rest N(0, noise_var) per element around it.
    noise = a[1:] - start.double().numpy()
    assert np.array_equal(a[0], start.numpy())
    assert abs(noise.std() / std - 1) < 0.02 and abs(noise.mean()) < 3 * std / np.sqrt(noise.size)
    # The update: softmax(-(c - min c) / (lambda * s)) with s = 1 or the costs' spread.
    s = 1.0 if scale == "none" else c.max() - c.min()
    w = np.exp(-(c - c.min()) / (lam * s))
    w /= w.sum()
    ess = 1 / (w**2).sum()  # effective sample size: a real average, not one sample or all
    assert 5 < ess < 0.2 * len(w), ess
    want = np.einsum("s,sha->ha", w, a)
    np.testing.assert_allclose(new.double().numpy(), want, rtol=0, atol=1e-6)
    np.testing.assert_allclose(mppi.last_weights.double().numpy(), w, rtol=1e-4, atol=1e-9)
    assert mppi.iterations == 1


def test_reset_zeroes_the_plan_and_cold_starts_and_reseeds():
    mppi = MPPI(OPTS, seed=5)
    evaluate, calls = _point_mass_cost(torch.zeros(3), OPTS.horizon)
    mppi.command(evaluate)
    mppi.command(evaluate)
    assert bool(mppi.plan.abs().sum() > 0) and mppi.iterations == 5 + 3
    mppi.reset()
    assert torch.equal(mppi.plan, torch.zeros(OPTS.horizon, 3)) and mppi.iterations == 0
    calls.clear()
    mppi.command(evaluate)
    assert len(calls) == OPTS.iters_first  # cold again: the first plan's iterations
    # reset(seed) draws what a fresh planner of that seed draws
    mppi.reset(seed=9)
    fresh = MPPI(OPTS, seed=9)
    assert torch.equal(mppi.sample(), fresh.sample())


def test_shift_edge_cases():
    for fill in ("zero", "repeat"):
        mppi = MPPI(dataclasses.replace(OPTS, warm_fill=fill), seed=0)
        plan = torch.arange(1, 9, dtype=torch.float32)[:, None].repeat(1, 3)
        mppi.plan = plan.clone()
        mppi.shift(0)
        assert torch.equal(mppi.plan, plan)  # nothing executed: nothing moves
        mppi.shift(7)  # one planned action left, then the fill
        want_tail = 0.0 if fill == "zero" else 8.0
        assert mppi.plan[:, 0].tolist() == [8.0] + [want_tail] * 7
        for n in (OPTS.horizon, OPTS.horizon + 3):  # the whole plan executed: nothing left
            mppi.plan = plan.clone()
            mppi.shift(n)
            assert torch.equal(mppi.plan, torch.zeros(OPTS.horizon, 3)), (fill, n)
        with pytest.raises(ValueError, match="n must be >= 0"):
            mppi.shift(-1)


def test_double_integrator_comes_to_rest_at_the_goal():
    # x' = x + v', v' = v + a: the action is an acceleration, so a plan must brake well before
    # the goal (it travels at ~18 mm per step on the way). Closed loop, replanning every 2 steps
    # with warm starts; over seeds 0-7 the final error is 1.4-2.7 mm and the speed at the end
    # 2-10% of the peak.
    opts = dataclasses.replace(
        OPTS, horizon=12, samples=128, noise_var=1e-6, temperature=0.02, max_action=0.004
    )
    opts = dataclasses.replace(opts, iters_first=8, iters_after=3)
    goal = torch.tensor([0.1, -0.06, 0.04])
    w = discount_weights(opts.horizon, 0.95)

    def run(seed: int):
        mppi = MPPI(opts, seed=seed)
        x, v = torch.zeros(3), torch.zeros(3)
        dist, speed = [], []
        for _ in range(0, 60, 2):

            def evaluate(actions, x=x, v=v):
                vs = v + torch.cumsum(actions, dim=1)
                xs = x + torch.cumsum(vs, dim=1)
                err = (xs - goal).square().sum(-1) + 4.0 * vs.square().sum(-1)
                return (w * err).sum(-1)

            plan = mppi.command(evaluate)
            assert float(plan.abs().max()) <= opts.max_action + 1e-7
            for a in plan[:2]:
                v = v + a
                x = x + v
                dist.append(float((x - goal).norm()))
                speed.append(float(v.norm()))
            mppi.shift(2)
        return x, dist, speed

    x, dist, speed = run(0)
    assert max(speed) > 0.01  # it had momentum to kill
    assert dist[-1] < 0.006  # at the goal (12 cm away at the start)
    assert max(dist[30:]) < 0.008  # and it stayed there: no overshoot swings
    assert speed[-1] < 0.15 * max(speed)  # at rest, not passing through
    assert torch.equal(x, run(0)[0])


# ------------------------------------------------------------------ the iCEM-style sampler

ICEM = dataclasses.replace(OPTS, noise_beta=2.0, elites=4, noise_decay=0.8)


@pytest.mark.parametrize("horizon", [8, 9])
def test_colored_noise_has_unit_variance_and_correlates_with_beta(horizon):
    gen = torch.Generator().manual_seed(0)
    lag1 = []
    for beta in (0.0, 1.0, 2.0):
        x = colored_noise(gen, (8000, horizon, 3), torch.float64, colored_weights(horizon, beta))
        assert x.shape == (8000, horizon, 3)
        var = x.var(dim=(0, 2))
        assert float((var - 1).abs().max()) < 0.05, (beta, var)  # every step: unit variance
        a, b = x[:, :-1].reshape(-1), x[:, 1:].reshape(-1)
        lag1.append(float(torch.corrcoef(torch.stack([a, b]))[0, 1]))
    assert abs(lag1[0]) < 0.03  # beta = 0 is white
    assert lag1[0] + 0.2 < lag1[1] < lag1[2] - 0.1  # smoother the larger beta


def test_default_sampler_draws_what_white_mppi_always_drew():
    mppi = MPPI(OPTS, seed=7)
    mppi.plan[:] = 0.001
    want = mppi.plan + torch.randn(
        (OPTS.samples, OPTS.horizon, 3), generator=torch.Generator().manual_seed(7)
    ) * (OPTS.noise_var**0.5)
    want[0] = mppi.plan
    assert torch.equal(mppi.sample(), want.clamp(-OPTS.max_action, OPTS.max_action))


def test_elites_are_the_best_samples_and_enter_the_next_iteration_and_replan():
    mppi = MPPI(ICEM, seed=1)
    evaluate, _ = _point_mass_cost(torch.zeros(3), ICEM.horizon)
    first = mppi.sample()
    assert torch.equal(first[0], mppi.plan)  # cold: no elites yet, only plan + noise
    costs = evaluate(first)
    costs[5] = float("nan")  # a failed rollout is never an elite
    mppi.update(first, costs)
    best = torch.argsort(torch.where(torch.isfinite(costs), costs, torch.inf))[: ICEM.elites]
    assert torch.equal(mppi.elites, first[best])
    nxt = mppi.sample()
    assert torch.equal(nxt[1 : 1 + ICEM.elites], first[best])
    assert torch.equal(nxt[0], mppi.plan)
    elites = mppi.elites.clone()
    mppi.shift(3)  # the elites move with the plan, their tail filled like the plan's
    assert torch.equal(mppi.elites[:, :-3], elites[:, 3:])
    assert torch.equal(mppi.elites[:, -3:], torch.zeros(ICEM.elites, 3, 3))
    mppi.reset()
    assert len(mppi.elites) == 0


def test_noise_decays_over_a_plans_iterations_and_restarts_at_the_next_plan():
    opts = dataclasses.replace(ICEM, elites=0, samples=4000, noise_beta=0.0, max_action=1.0)
    mppi = MPPI(opts, seed=2)
    std = opts.noise_var**0.5

    def spread() -> float:
        s = mppi.sample()
        return float((s[1:] - mppi.plan).std())

    zeros = lambda a: torch.zeros(len(a))  # noqa: E731
    n = mppi.begin()
    seen = []
    for _ in range(n):
        seen.append(spread())
        mppi.update(mppi.sample(), zeros(mppi.sample()))
    for i, s in enumerate(seen):
        assert abs(s / (std * opts.noise_decay**i) - 1) < 0.05, (i, s)
    mppi.begin()
    assert abs(spread() / std - 1) < 0.05  # a new plan starts wide again


def test_icem_options_reach_the_goal_with_a_quarter_of_the_samples():
    # The point mass closed loop with 8 samples instead of 32: colored noise, elites and decay
    # end closer to the goal than white noise with the same rollouts, on every seed.
    few = dataclasses.replace(OPTS, samples=8)
    icem = dataclasses.replace(few, noise_beta=2.0, elites=2, noise_decay=0.8)
    for seed in range(4):
        white = float((_closed_loop(few, seed)[0] - GOAL).norm())
        smart = float((_closed_loop(icem, seed)[0] - GOAL).norm())
        assert smart < 0.01, (seed, smart)
        assert smart <= white, (seed, smart, white)


def test_icem_options_are_checked():
    for bad, match in (
        ({"noise_beta": -1.0}, "noise_beta"),
        ({"elites": OPTS.samples}, "elites"),
        ({"noise_decay": 0.0}, "noise_decay"),
        ({"noise_decay": 1.5}, "noise_decay"),
    ):
        with pytest.raises(ValueError, match=match):
            MPPI(dataclasses.replace(OPTS, **bad))
    with pytest.raises(config.ConfigError, match="plan.elites"):
        config.preset("tiny", ["plan.elites=8"])
    paper = MPPIOptions.from_config(config.preset("paper").plan, 0.02)
    assert (paper.noise_beta, paper.elites, paper.noise_decay) == (0.0, 0, 1.0)  # as written
